"""Training images: calibrated sources warped to random cameras, augmented, blurred alike."""
