"""Training: the jitted steps, the run loop, configs and presets, the command line's parser."""
