"""The torch engine under every model: the one training loop, run directories, checkpoints,
TensorBoard events, plots and `--compile`."""
