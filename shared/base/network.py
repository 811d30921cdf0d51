"""Whether this process may use the network: `--offline`, `$FEDGRASP_OFFLINE` or `$HF_HUB_OFFLINE`.

Commands that download (the YCB objects, pretrained weights) ask `offline()` first. The command
line's `--offline` calls `go_offline()`, which sets both variables, so child processes (a Flower
app, a rendering worker) and `huggingface_hub` itself stay offline too.
"""

from __future__ import annotations

import os

OFFLINE_ENV = "FEDGRASP_OFFLINE"
_TRUE = {"1", "true", "yes", "on"}


def offline() -> bool:
    return any(os.environ.get(v, "").strip().lower() in _TRUE for v in (OFFLINE_ENV, "HF_HUB_OFFLINE"))


def go_offline() -> None:
    os.environ[OFFLINE_ENV] = "1"
    os.environ["HF_HUB_OFFLINE"] = "1"
