"""Guards for user input and outputs: argument checks, writable outputs, atomic writes, signals.

Every command validates its arguments and checks that its outputs can be written before any
work starts (``require``, ``require_int``, ``check_writable``); errors are ``UserError`` (a
ValueError), which the ``aslam`` command prints as one line with exit status 2.

Outputs are written atomically: ``atomic_path`` hands out a hidden temporary name beside the
target (``.<name>.tmp<pid>``) and renames it into place only on success; on any exception,
Ctrl-C or (inside ``terminate_raises``) SIGTERM the temporary is removed and an existing target
is left as it was. A run killed with SIGKILL cannot clean up: ``clean_stale_tmp`` removes such
leftovers (files whose writing process no longer runs) at the next run.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = [
  "UserError",
  "require",
  "require_int",
  "check_writable",
  "atomic_path",
  "atomic_write_text",
  "tmp_name",
  "clean_stale_tmp",
  "terminate_raises",
  "pid_alive",
  "atomic_savefig",
  "staged_files",
  "one_line_text",
  "xml_comment_text",
]


class UserError(ValueError):
  """A bad argument, input file or output path; the message names it."""


def require(cond: bool, message: str) -> None:
  """UserError(message) unless ``cond``."""
  if not cond:
    raise UserError(message)


def require_int(name: str, value: int | None, minimum: int = 1, allow_none: bool = False) -> None:
  """``value`` is an int >= ``minimum`` (None only with ``allow_none``); UserError naming ``name`` otherwise."""
  if value is None and allow_none:
    return
  if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
    raise UserError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _first_existing(path: Path) -> Path:
  p = path
  while not p.exists() and p != p.parent:
    p = p.parent
  return p


def check_writable(path: str | Path, what: str = "output", is_file: bool = False) -> Path:
  """Checks, before any work, that ``path`` (a folder; with ``is_file`` a file) can be written.

  Nothing is left behind: folders that do not exist yet are not created; a probe file is created
  and removed in the nearest existing ancestor (so read-only mounts and missing permissions are
  found even when running as root). Returns ``path`` as a Path; UserError naming it otherwise.
  """
  path = Path(path)
  if is_file:
    if path.is_dir():
      raise UserError(f"{what} {path} is a folder, not a file")
    folder = path.parent
  else:
    if path.exists() and not path.is_dir():
      raise UserError(f"{what} {path} exists and is not a folder")
    folder = path
  base = _first_existing(folder.absolute())
  if not base.is_dir():
    raise UserError(f"{what} {path} cannot be created: {base} is not a folder")
  try:
    fd, probe = tempfile.mkstemp(prefix=".aslam-write-probe", dir=base)
    os.close(fd)
    os.unlink(probe)
  except OSError as e:
    raise UserError(f"{what} {path} is not writable ({base}: {e.strerror or e})") from None
  return path


def tmp_name(path: str | Path) -> Path:
  """The hidden temporary name of ``path`` for this process: ``.<name>.tmp<pid>`` in the same folder."""
  path = Path(path)
  return path.with_name(f".{path.name}.tmp{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
  """Yields a temporary path to write ``path`` through; renamed onto ``path`` when the block ends
  normally, removed (file or folder) when it raises (KeyboardInterrupt and SystemExit included)."""
  path = Path(path)
  tmp = tmp_name(path)
  try:
    yield tmp
    os.replace(tmp, path)
  except BaseException:
    _remove(tmp)
    raise


def _remove(p: Path) -> None:
  if p.is_dir() and not p.is_symlink():
    shutil.rmtree(p, ignore_errors=True)
  else:
    p.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_files(folder: str | Path) -> Iterator:
  """Several outputs of one command, all or none: yields ``stage(name) -> temporary path`` for files
  in ``folder``; when the block ends normally every temporary is renamed onto its target (renames
  only, after all the work), else (an error, Ctrl-C, SIGTERM) every temporary is removed and the
  previous outputs are left as they were."""
  folder = Path(folder)
  staged: list[tuple[Path, Path]] = []

  def stage(name: str) -> Path:
    target = folder / name
    tmp = tmp_name(target)
    staged.append((tmp, target))
    return tmp

  try:
    with terminate_raises():
      yield stage
      for tmp, target in staged:
        os.replace(tmp, target)
  except BaseException:
    for tmp, _ in staged:
      _remove(tmp)
    raise


def atomic_write_text(path: str | Path, text: str) -> None:
  """Writes ``text`` to ``path`` through a temporary file and a rename (never half-written)."""
  with atomic_path(path) as tmp:
    tmp.write_text(text)


def atomic_savefig(fig, path: str | Path, **kwargs) -> Path:
  """``fig.savefig`` to ``path`` through a temporary file (the format from the suffix, default PNG)."""
  path = Path(path)
  fmt = kwargs.pop("format", None) or (path.suffix[1:].lower() or "png")
  with atomic_path(path) as tmp:
    fig.savefig(tmp, format=fmt, **kwargs)
  return path


def one_line_text(text: str) -> str:
  """``text`` as one line of printable characters (newlines, tabs and control characters become spaces):
  safe to put into a file header or a log line whatever a foreign file name holds."""
  return "".join(c if c.isprintable() else " " for c in str(text))


def xml_comment_text(text: str) -> str:
  """``text`` safe inside an XML comment: one printable line without '--' (so without '-->') and not ending in '-'."""
  text = one_line_text(text)
  while "--" in text:
    text = text.replace("--", "- -")
  return text.rstrip("-")


def pid_alive(pid: int) -> bool:
  """Whether a process ``pid`` exists (on this host)."""
  if pid <= 0:
    return False
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


_TMP = re.compile(r"^\..+\.tmp(\d+)(\..*)?$")


def clean_stale_tmp(folder: str | Path, prefix: str = "") -> list[Path]:
  """Removes temporaries (``.<name>.tmp<pid>[...]``, see ``tmp_name``) left in ``folder`` by a
  process that no longer runs (a SIGKILLed run); with ``prefix`` only names starting with it.
  Returns what was removed."""
  folder = Path(folder)
  removed: list[Path] = []
  if not folder.is_dir():
    return removed
  for p in folder.iterdir():
    m = _TMP.match(p.name)
    if not m or not p.name.startswith(prefix) or pid_alive(int(m.group(1))):
      continue
    _remove(p)
    removed.append(p)
  return removed


class Terminated(SystemExit):
  """Raised in the main thread on SIGTERM inside ``terminate_raises`` (exit status 128 + 15)."""


@contextlib.contextmanager
def terminate_raises() -> Iterator[None]:
  """Within the block SIGTERM raises ``Terminated`` in the main thread, so ``finally`` blocks and
  ``atomic_path`` clean up as they do on Ctrl-C. No-op outside the main thread."""
  try:
    old = signal.getsignal(signal.SIGTERM)

    def _raise(signum, frame):
      raise Terminated(128 + signum)

    signal.signal(signal.SIGTERM, _raise)
  except ValueError:  # not the main thread
    yield
    return
  try:
    yield
  finally:
    signal.signal(signal.SIGTERM, old)
