"""Lightning wiring: the NEBP+ networks in the loop of the BP tracker, the losses, validation with the devkit."""
