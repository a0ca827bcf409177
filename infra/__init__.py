"""Run infrastructure around the algorithm: CLI generation, run folder, checkpoints and resume,
replay persistence, signals, logging, memory checks, rendering backends. The model modules never
import it."""
