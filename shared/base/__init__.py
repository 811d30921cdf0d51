"""Utilities every layer uses and that import no torch: atomic files, user errors, the network
switch, process groups and the private network, the CLI runner, pretrained weights' locations."""
