"""mVNeRF: the image-conditioned multi-view NeRF backbone (thesis 3.2.1, appendix B).

One module per concept: `encoding` (positional encoding), `rays`, `sampler` (stratified and
importance samples), `renderer` (volume rendering), `vit` and `encoder` (visual embedding),
`field` (the conditioned MLP), `model` (the composed backbone), `schedule`, `data`, `train`,
`evaluate`.
"""
