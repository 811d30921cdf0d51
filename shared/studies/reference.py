"""The thesis's own results, to print beside ours: per table, values for SCENARIOS (prism-simple,
YCB-simple, prism-clutter, YCB-clutter) and then the mean, exactly as the thesis prints them."""

BACKBONES = ("pool", "pool-fed", "fed")

# tables 5.1-5.5: the federated comparison (1-view backbones, dGrasp 1v, tuned dGrasp 1v policy)
THESIS = {
    "psnr": {
        "pool": (26.30, 28.13, 25.86, 26.93, 26.80),
        "pool-fed": (27.46, 26.70, 26.73, 25.41, 26.58),
        "fed": (25.60, 26.75, 25.26, 25.73, 25.83),
    },
    "ssim": {
        "pool": (0.907, 0.936, 0.908, 0.919, 0.918),
        "pool-fed": (0.929, 0.912, 0.922, 0.885, 0.912),
        "fed": (0.898, 0.915, 0.896, 0.897, 0.901),
    },
    "lpips": {
        "pool": (0.201, 0.149, 0.194, 0.176, 0.180),
        "pool-fed": (0.162, 0.171, 0.166, 0.208, 0.177),
        "fed": (0.224, 0.193, 0.219, 0.219, 0.214),
    },
    "strict_success": {
        "pool": (0.82, 0.46, 0.77, 0.43, 0.62),
        "pool-fed": (0.84, 0.41, 0.74, 0.43, 0.60),
        "fed": (0.82, 0.43, 0.75, 0.41, 0.60),
    },
    "lifted_with_recovery": {
        "pool": (0.90, 0.49, 0.94, 0.62, 0.74),
        "pool-fed": (0.95, 0.46, 0.95, 0.55, 0.73),
        "fed": (0.95, 0.52, 0.92, 0.55, 0.74),
    },
}

TABLES = (
    ("5.1", "psnr", "Novel view synthesis: PSNR (dB, higher is better)"),
    ("5.2", "ssim", "Novel view synthesis: SSIM (higher is better)"),
    ("5.3", "lpips", "Novel view synthesis: LPIPS (AlexNet, lower is better)"),
    ("5.4", "strict_success", "dGrasp in simulation: strict success rate"),
    ("5.5", "lifted_with_recovery", "dGrasp in simulation: object-lifted rate with recovery"),
)

# table 5.6: real-world grasp success over 14 objects x 10 trials (reference only: no real robot here)
REAL_WORLD = {"pool": 71, "pool-fed": 67, "fed": 44}

# table 3.3: 1-view vs 3-view mVNeRF trained on prism-simple (two decimals, as printed)
VIEWS = {
    "psnr": {1: (27.02, 25.88, 25.75, 24.92, 25.89), 3: (31.91, 30.14, 29.73, 28.00, 29.94)},
    "ssim": {1: (0.92, 0.90, 0.91, 0.89, 0.91), 3: (0.97, 0.96, 0.96, 0.94, 0.96)},
    "lpips": {1: (0.17, 0.18, 0.17, 0.20, 0.18), 3: (0.07, 0.08, 0.08, 0.10, 0.08)},
}

# grasp model variants: (variant, views) -> the thesis's name
MODEL_NAMES = {
    ("base", 1): "base grasp 1v",
    ("grasp", 1): "mVNeRF grasp 1v",
    ("dgrasp", 1): "mVNeRF dGrasp 1v",
    ("base", 3): "base grasp 3v",
    ("grasp", 3): "mVNeRF grasp 3v",
    ("dgrasp", 3): "mVNeRF dGrasp 3v",
}

# tables 3.5 / 3.6: the default policy, 4 runs (no dGrasp in chapter 3)
DEFAULT_POLICY = {
    "strict_success": {
        ("base", 1): (0.77, 0.54, 0.72, 0.51, 0.64),
        ("grasp", 1): (0.83, 0.64, 0.85, 0.47, 0.70),
        ("base", 3): (0.71, 0.46, 0.61, 0.52, 0.58),
        ("grasp", 3): (0.85, 0.55, 0.85, 0.55, 0.71),
    },
    "lifted_with_recovery": {
        ("base", 1): (0.98, 0.70, 0.97, 0.75, 0.86),
        ("grasp", 1): (0.98, 0.76, 0.99, 0.64, 0.85),
        ("base", 3): (0.95, 0.68, 0.94, 0.81, 0.86),
        ("grasp", 3): (0.99, 0.74, 0.98, 0.72, 0.87),
    },
}

# tables 4.3 / 4.4: each model with its tuned policy (table 4.2), 6 runs
TUNED_POLICY = {
    "strict_success": {
        ("base", 1): (0.75, 0.50, 0.73, 0.52, 0.63),
        ("grasp", 1): (0.89, 0.59, 0.76, 0.53, 0.69),
        ("dgrasp", 1): (0.84, 0.50, 0.79, 0.42, 0.64),
        ("base", 3): (0.58, 0.47, 0.57, 0.49, 0.53),
        ("grasp", 3): (0.79, 0.54, 0.72, 0.48, 0.63),
        ("dgrasp", 3): (0.94, 0.55, 0.88, 0.52, 0.72),
    },
    "lifted_with_recovery": {
        ("base", 1): (0.95, 0.73, 0.97, 0.77, 0.86),
        ("grasp", 1): (0.98, 0.77, 0.98, 0.69, 0.86),
        ("dgrasp", 1): (0.95, 0.60, 0.95, 0.54, 0.76),
        ("base", 3): (0.88, 0.77, 0.89, 0.77, 0.83),
        ("grasp", 3): (0.97, 0.77, 0.96, 0.70, 0.85),
        ("dgrasp", 3): (1.00, 0.71, 1.00, 0.71, 0.85),
    },
}

# table 5.7: language-conditioned grasping (CLIP policy; random baseline, which is always "lifted")
LANGUAGE: dict[str, dict[str, float | None]] = {
    "clip": {"success": 0.933, "colour": 0.614, "shape": 0.772, "both": 0.578},
    "random": {"success": None, "colour": 0.472, "shape": 0.547, "both": 0.372},
}
