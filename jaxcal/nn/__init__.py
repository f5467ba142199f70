"""The network: ResNet-34 with its heads, Winograd convolutions, XLA options, model files."""
