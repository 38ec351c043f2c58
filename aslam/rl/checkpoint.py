"""Safe checkpoint loading: the one place where aslam opens a ``.pt`` file.

Checkpoints are meant to be shared, so a checkpoint is untrusted input. ``torch.load`` with
weights-only mode off (rsl-rl's ``OnPolicyRunner.load``) unpickles arbitrary objects, i.e. runs
whatever code the file names. ``load_checkpoint`` always passes ``weights_only=True``: torch's
restricted unpickler then builds only tensors, storages, ``OrderedDict`` and the plain Python
containers and scalars (dict, list, tuple, set, str, bytes, int, float, bool, None), plus the
types in ``SAFE_GLOBALS``. A file that names anything else is refused before any of it runs.

aslam's own checkpoints (``AslamRunner.save``: actor / critic / optimizer state dicts, the
iteration count and ``infos`` = the resolved configuration as plain JSON-like data; slim exports:
the actor and the infos) need nothing beyond torch's default allow-list, so ``SAFE_GLOBALS`` is
empty. Errors are ``CheckpointError`` (a ValueError) and name the file.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "SAFE_GLOBALS", "load_checkpoint"]

SAFE_GLOBALS: tuple[Any, ...] = ()
"""Types allowed in a checkpoint besides torch's default weights-only allow-list (tensors,
storages, OrderedDict, plain containers and scalars). aslam's checkpoints need none."""


class CheckpointError(ValueError):
  """A checkpoint file that cannot or must not be loaded; the message names the file."""


def load_checkpoint(
  path: str | Path, map_location: str | torch.device | None = "cpu", require: Iterable[str] = ("actor_state_dict",)
) -> dict[str, Any]:
  """The dict stored in the checkpoint ``path``, loaded with ``torch.load(weights_only=True)``.

  Args:
    path: a ``.pt`` file written by ``torch.save`` (aslam: ``AslamRunner.save`` or ``aslam export``).
    map_location: device for the tensors (as ``torch.load``).
    require: keys the dict must hold.

  Raises:
    CheckpointError: the file is missing, not a torch checkpoint, truncated, holds objects outside
      the allow-list (a pickled payload: refused, nothing of it runs), is not a dict, or lacks a
      key of ``require``. The message names the file.
  """
  path = Path(path)
  if not path.is_file():
    raise CheckpointError(f"checkpoint not found: {path}")
  try:
    with torch.serialization.safe_globals(list(SAFE_GLOBALS)), warnings.catch_warnings():
      warnings.simplefilter("ignore")  # torch warns about the pickle protocol of a foreign file before refusing it
      data = torch.load(path, map_location=map_location, weights_only=True)
  except pickle.UnpicklingError as e:
    why = str(e).strip().splitlines()
    detail = next((ln.strip() for ln in why if "GLOBAL" in ln or "Unsupported" in ln), why[0] if why else type(e).__name__)
    raise CheckpointError(
      f"refused to load {path}: it holds objects other than tensors and plain data, which could run code when loaded ({detail}); "
      "aslam loads checkpoints with torch.load(weights_only=True) only"
    ) from None
  except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError, IndexError, TypeError, AttributeError) as e:
    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
    raise CheckpointError(f"{path} is not a readable torch checkpoint (corrupt or truncated?): {type(e).__name__} {first}".rstrip()) from None
  if not isinstance(data, dict):
    raise CheckpointError(f"{path} is not an aslam checkpoint: it holds a {type(data).__name__}, not a dict")
  missing = [k for k in require if k not in data]
  if missing:
    raise CheckpointError(f"{path} is not an aslam checkpoint: no {', '.join(missing)}")
  return data
