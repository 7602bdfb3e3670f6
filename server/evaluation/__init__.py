"""The evaluation harness: the paper's experiments run closed loop in the simulated world."""
