"""The representation losses the paper compares R2-Dreamer against (paper §4): the DreamerV3
image decoder, Dreamer-InfoNCE and DreamerPro. The R2 loss itself is the top-level r2_loss.py."""
