"""Driving with her: receding-horizon shared control (Alg. 4), learning her while driving, and the gymnasium environment."""
