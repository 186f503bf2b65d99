"""`mamba-policy train`: fit a policy preset on a task's demonstrations.

A run directory (:class:`mamba_policy.layout.RunLayout`) holds ``run.json`` (the full configuration, and
what ran: the policy type, sampler, sampling steps and fast paths), ``log.jsonl``, ``tb/`` (TensorBoard),
``summary.json`` and ``checkpoints/{last,best}``. ``last`` carries ``training_state/`` so ``--resume``
continues bit-for-bit. The pieces: :mod:`.config` (what a run is), :mod:`.loop` (the :class:`Trainer`, read
top to bottom in ``Trainer.fit``), :mod:`.rundir` (the run directory's lock, log, run.json and refused
writes), :mod:`.state` (the checkpoint's training state), :mod:`.cli` (the command). :mod:`.distill` extends
the trainer for consistency distillation.
"""

from ..layout import STATE_DIR
from .cli import add_cli
from .config import RunConfig, TrainConfig, default_data_path, load_run_config, run_config_from_dict
from .loop import Trainer, ensure_demos, make_ema, make_optimizer, sr_k, train
from .state import Progress, load_training_state, save_checkpoint

__all__ = ["STATE_DIR", "Progress", "RunConfig", "TrainConfig", "Trainer", "add_cli", "default_data_path",
           "ensure_demos", "load_run_config", "load_training_state", "make_ema", "make_optimizer",
           "run_config_from_dict", "save_checkpoint", "sr_k", "train"]
