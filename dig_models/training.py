"""The training loop of the trainers (:mod:`dig_models.train_sdf`, :mod:`dig_models.train_skinning`,
:mod:`dig_models.pose_prior_train`): steps, progress bar, atomic checkpoints, exact resume.

A trainer seeds with :func:`seed_everything`, builds its model and optimiser, makes a
:class:`TrainLoop` and calls :meth:`TrainLoop.run` with its step function. A step draws its
batch from ``loop.rng`` (numpy) or ``loop.generator`` (torch), computes its loss, calls
:meth:`TrainLoop.optimise` (once, or once per batch of an epoch) and returns the terms to log;
the loop then steps the scheduler.

A checkpoint holds the trainer's ``state`` (modules, tensors, anything with ``state_dict``) and
``extra`` items, the optimiser, the scheduler, the step, the elapsed seconds, the logged history,
the last terms, and every random state a step can read: ``loop.rng``, ``loop.generator``,
torch's global CPU (and, once initialised, CUDA) generators, numpy's and Python's global ones.
Resuming restores all of them, so an interrupted run continues with the numbers an
uninterrupted one would have produced. Checkpoints are written under a temporary name and
renamed (:func:`dig_models.files.atomic_torch_save`): an interrupted write leaves the previous
checkpoint in place.
"""
from __future__ import annotations

import random
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def seed_everything(seed: int) -> None:
    """Seed torch's global generators, numpy's global generator and Python's ``random``."""
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _state_of(obj):
    import torch

    if isinstance(obj, dict):
        return {k: _state_of(v) for k, v in obj.items()}
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    return obj.state_dict()


def _load_into(obj, saved) -> None:
    import torch

    if isinstance(obj, dict):
        for k, v in obj.items():
            _load_into(v, saved[k])
    elif isinstance(obj, torch.Tensor):
        with torch.no_grad():
            obj.copy_(saved)
    else:
        obj.load_state_dict(saved)


def _default_postfix(terms: dict[str, float]) -> dict[str, str]:
    return {k: f"{v:.4g}" for k, v in terms.items()}


class TrainLoop:
    """Steps ``0 … steps − 1`` of one training run, with checkpoints and resume.

    Args:
        steps: steps of the whole run.
        optimizer: a torch optimiser; :meth:`optimise` steps it.
        scheduler: stepped once after every step, or None.
        state: what the checkpoint holds of the trainer, by key: modules, optimisable tensors
            (restored in place) or dicts of these (saved as dicts).
        checkpoint: the checkpoint file, or None for none.
        seed: seed of ``loop.rng`` (``np.random.default_rng``) and ``loop.generator``
            (``torch.Generator``).
        extra: items saved as they are (configs, the ids of the training data).
        on_load: ``on_load(ck, path)`` is called with a checkpoint's dict before it is restored;
            it raises ValueError when the checkpoint belongs to another run.
        resume: continue from ``checkpoint`` when it exists.
        checkpoint_seconds: write a checkpoint after a step when this many seconds have passed
            since the last one; None: not by time.
        checkpoint_every: write a checkpoint after every this many steps; None: not by count.
            A checkpoint is also written when :meth:`run` ends.
        stop_at: end :meth:`run` at this step (as an interruption would); None: at ``steps``.
        stop_after: end :meth:`run` after this many steps of this call; None: no limit.
        time_limit: end :meth:`run` after the step that passes this many seconds since the loop
            was made; None: no limit.
        progress: show a tqdm bar.
        desc, unit: the bar's label and unit (also in the resume note).
        log_every: steps between entries of ``history`` (step 1 and the last step are logged too).
        postfix: terms → the bar's postfix (default: every term to 4 significant digits).
    """

    def __init__(self, steps: int, optimizer, scheduler=None, *, state: dict, checkpoint: Path | None, seed: int,
                 extra: dict | None = None, on_load: Callable[[dict, Path], None] | None = None,
                 resume: bool = False, checkpoint_seconds: float | None = None, checkpoint_every: int | None = None,
                 stop_at: int | None = None, stop_after: int | None = None, time_limit: float | None = None,
                 progress: bool = True, desc: str = "train", unit: str = "step", log_every: int = 25,
                 postfix: Callable[[dict[str, float]], dict] | None = None):
        import torch

        self.steps, self.optimizer, self.scheduler, self.state = steps, optimizer, scheduler, state
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.extra = dict(extra or {})
        self.checkpoint_seconds, self.checkpoint_every = checkpoint_seconds, checkpoint_every
        self.stop_at, self.stop_after, self.time_limit = stop_at, stop_after, time_limit
        self.progress, self.desc, self.unit, self.log_every = progress, desc, unit, log_every
        self.postfix = postfix or _default_postfix
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.step, self.elapsed = 0, 0.0
        self.history: list[dict] = []
        self.terms: dict[str, float] = {}
        if resume and self.checkpoint is not None and self.checkpoint.is_file():
            self._restore(on_load)
        self.start = self.step
        self.t_made = time.time()

    # ------------------------------------------------------------------ state
    def _restore(self, on_load) -> None:
        import torch

        path = self.checkpoint
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # torch raises several types for truncated or foreign files
            raise ValueError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e}); delete it to start over") from None
        if not isinstance(ck, dict):
            raise ValueError(f"{path}: not a training checkpoint; delete it to start over")
        if on_load is not None:
            on_load(ck, path)
        if "step" not in ck:
            raise ValueError(f"{path}: not a training checkpoint; delete it to start over")
        for k, obj in self.state.items():
            _load_into(obj, ck[k])
        self.optimizer.load_state_dict(ck["optimizer"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(ck["scheduler"])
        if "rng" in ck:
            self.rng.bit_generator.state = ck["rng"]
        if "generator" in ck:
            self.generator.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        if "numpy_rng" in ck:
            np.random.set_state(ck["numpy_rng"])
        if "python_rng" in ck:
            random.setstate(ck["python_rng"])
        self.step, self.elapsed = ck["step"], ck.get("elapsed", 0.0)
        self.history, self.terms = ck.get("history", []), ck.get("terms", {})
        print(f"resuming {path} at {self.unit} {self.step}/{self.steps}", file=sys.stderr)

    def state_dict(self) -> dict:
        """The checkpoint's contents."""
        import torch

        return {**self.extra, **{k: _state_of(v) for k, v in self.state.items()},
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
                "rng": self.rng.bit_generator.state, "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
                "numpy_rng": np.random.get_state(), "python_rng": random.getstate(),
                "step": self.step, "elapsed": self.elapsed, "history": self.history, "terms": self.terms}

    def save(self) -> None:
        """Write the checkpoint (atomically); nothing without a checkpoint path."""
        from dig_models.files import atomic_torch_save

        if self.checkpoint is not None:
            atomic_torch_save(self.state_dict(), self.checkpoint)

    # ------------------------------------------------------------------ stepping
    @property
    def complete(self) -> bool:
        """All ``steps`` done."""
        return self.step >= self.steps

    @property
    def done(self) -> bool:
        """Complete, or stopped by ``stop_at`` / ``stop_after`` / ``time_limit``."""
        return self.complete or (self.stop_at is not None and self.step >= self.stop_at) or \
            (self.stop_after is not None and self.step - self.start >= self.stop_after) or \
            (self.time_limit is not None and time.time() - self.t_made > self.time_limit)

    def optimise(self, loss, clip_grad_norm: float | None = None) -> None:
        """One optimiser step on ``loss``: zero the gradients, backpropagate, clip the gradient
        norm of the optimiser's parameters to ``clip_grad_norm`` (None: no clipping), step."""
        import torch

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if clip_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_([p for g in self.optimizer.param_groups for p in g["params"]],
                                           clip_grad_norm)
        self.optimizer.step()

    def run(self, step: Callable[[TrainLoop], dict]) -> TrainLoop:
        """Call ``step(loop)`` until :attr:`done`, then write the checkpoint.

        ``step`` returns its terms by name (floats or scalar tensors); ``terms`` holds the last,
        ``history`` every ``log_every``-th as ``{'step': …, **terms}``.
        """
        from tqdm import tqdm

        t_run, elapsed0, t_saved = time.time(), self.elapsed, time.time()
        bar = tqdm(total=self.steps, initial=self.step, desc=self.desc, unit=self.unit, disable=not self.progress)
        try:
            while not self.done:
                terms = step(self)
                if self.scheduler is not None:
                    self.scheduler.step()
                self.step += 1
                self.terms = {k: float(v.detach() if hasattr(v, "detach") else v) for k, v in terms.items()}
                if self.step == 1 or self.step % self.log_every == 0 or self.step == self.steps:
                    self.history.append({"step": self.step, **self.terms})
                bar.set_postfix(self.postfix(self.terms), refresh=False)
                bar.update(1)
                self.elapsed = elapsed0 + time.time() - t_run
                if (self.checkpoint_every is not None and self.step % self.checkpoint_every == 0) or \
                        (self.checkpoint_seconds is not None and time.time() - t_saved > self.checkpoint_seconds):
                    self.save()
                    t_saved = time.time()
        finally:
            bar.close()
        self.elapsed = elapsed0 + time.time() - t_run
        self.save()
        return self
