"""See it in 3D: rerun recordings of datasets (:mod:`.dataset`), evaluation rollouts (:mod:`.rollout`) and
the robot runner's telemetry (:mod:`.telemetry`), saved as ``.rrd`` files, served to rerun's web viewer or
shown in its native viewer. Needs the ``viz`` extra (``pip install 'mamba-policy[viz]'``); nothing else in
the package imports this module, so training, evaluation and the robot loop run without it.
"""

from __future__ import annotations

from typing import Any

EXTRA_HINT = "pip install 'mamba-policy[viz]'"


def require_rerun() -> Any:
    """The ``rerun`` module, or a ValueError saying which extra brings it (the CLI prints it as one line)."""
    try:
        import rerun
    except ModuleNotFoundError as err:
        if err.name not in ("rerun", "rerun_bindings"):
            raise
        raise ValueError(f"the viewer needs rerun-sdk (the viz extra): {EXTRA_HINT}") from None
    return rerun
