"""The grasp value model (SPD, readout, losses), its training, and the implicit policy."""
