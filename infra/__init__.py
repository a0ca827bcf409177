"""The run around the algorithm: CLI generation, the device, the run folder and its lock,
checkpoints and resume, replay persistence, signals, logging, memory checks, the dry run and
videos. The paper modules never import it, and it imports neither ``envs`` nor a suite: its
caller (``train.py``) passes it the agent's and the envs' factories."""
