"""What crosses between a federation's processes: the federation file, the settings contract,
TLS and loopback rules, and the weights' wire packing. Imports no torch."""
