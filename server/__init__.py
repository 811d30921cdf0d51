"""The Flower ServerApp (FedAvg of mVNeRF weights, per-round checkpoints and evaluation) and the
`server` command. Arrives with the federation; nothing here yet."""
