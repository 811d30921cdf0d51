"""Typed configuration of every part, as plain frozen dataclasses (no torch, no pybullet).

`render` (dataset images), `nerf` (the mVNeRF backbone and its training), `grasp` (grasp-value
training), `policy` (the implicit policy and its TOML file), `compare` (the comparison's size).
`shared.config.presets` composes them into the `tiny` / `small` / `paper` presets.
"""
