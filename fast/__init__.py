"""Exact speed rewrites of pieces that the top-level modules define in their plain form. Each is
tested equal to its plain form (values and gradients); ``fast.enable()`` switches them on."""
