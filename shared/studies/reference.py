"""The thesis's own results for the three backbones (tables 5.1-5.5), to print beside ours."""

BACKBONES = ("pool", "pool-fed", "fed")

# per backbone: values for SCENARIOS, then the mean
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
    ("5.4", "strict_success", "dGrasp-1v in simulation: strict success rate"),
    ("5.5", "lifted_with_recovery", "dGrasp-1v in simulation: object-lifted rate with recovery"),
)
