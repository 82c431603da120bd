"""Master-to-robot calibration (the paper's Method §Calibration): fit, store and apply A_p and A_o."""
