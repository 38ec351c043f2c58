"""A Python that starts warm: for the tests that run CLI commands (the GPU scripts, the signal tests).

Each `python -m aslam ...` pays about 8 s of CPU importing torch, Warp, MuJoCo-Warp and tensordict
before it does anything; the tiny runs of ``tools/gpu/*.sh`` then take a second or two. This module
imports those once, in a server, and runs every command in a fork of it:

  python tests/warm_python.py serve SOCKET      # the server (the ``warm_python`` fixture starts it)
  python tests/warm_python.py run SOCKET ARGS   # what a script runs as `$PY ARGS`: `-m aslam ...`, `-c CODE` or `FILE ...`

The client hands the server its argument list, working directory, environment, open-file limit
(`ulimit -n`) and its stdin, stdout and stderr (as file descriptors over the Unix socket), forwards
SIGTERM, SIGINT and SIGHUP to the command, and exits with the command's status (128 + the signal
when a signal ended it). The command, a fork of the server, runs as `python ARGS` would:
`sys.argv`, `sys.path[0]`, `__main__`, the working directory, the environment and the open-file
limit are the client's. A fork ends itself when its client goes away (a `timeout -k` or a SIGKILL
that killed the client). Nothing here is part of the package: it only makes the CLI-heavy tests
(the GPU scripts, the signal tests) cheaper, and every command still runs the package's real entry
points; signals reach it as they would reach `python ARGS`, and a SIGKILLed client is followed by a
SIGKILL of the command.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

PRELOAD = (
  "torch",
  "warp",
  "mujoco_warp",
  "tensordict",
  "rsl_rl.runners",
  "aslam.cli",
  "aslam.env",
  "aslam.eval.run",
  "aslam.eval.figures",
  "aslam.ros2.record",
  "matplotlib.pyplot",
)
"""Imported once by the server. matplotlib.pyplot and the figure modules are about 2.5 s of each
``aslam eval`` (its figures); pyplot picks no backend at import (aslam.eval.figures picks Agg)."""


def _hash_warp_modules() -> None:
  """Hashes every Warp module imported so far (MuJoCo-Warp's and aslam's), which Warp does at a
  module's first launch in each process: the forks inherit the hashes. No module is compiled or loaded
  here, and a command that defines its own kernels hashes those itself."""
  try:
    from warp._src.context import user_modules
  except ImportError:  # another Warp: the commands hash as usual
    return
  for module in list(user_modules.values()):
    module.get_module_hash()


def _send(sock: socket.socket, data: bytes) -> None:
  sock.sendall(struct.pack("!I", len(data)) + data)


def _recv(sock: socket.socket) -> bytes | None:
  head = _recv_exact(sock, 4)
  return None if head is None else _recv_exact(sock, struct.unpack("!I", head)[0])


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
  buf = b""
  while len(buf) < n:
    chunk = sock.recv(n - len(buf))
    if not chunk:
      return None
    buf += chunk
  return buf


def _command(conn: socket.socket, fds: list[int], req: dict) -> None:
  """In the fork: become `python ARGS` with the client's stdio, directory and environment, then report."""
  import runpy
  import threading
  import traceback

  for target, fd in enumerate(fds):
    os.dup2(fd, target)
    os.close(fd)
  os.chdir(req["cwd"])
  resource.setrlimit(resource.RLIMIT_NOFILE, tuple(req["nofile"]))  # the client's open-file limit (`ulimit -n`)
  os.environ.clear()
  os.environ.update(req["env"])
  for stream in (sys.stdout, sys.stderr):
    stream.reconfigure(line_buffering=True, write_through=bool(os.environ.get("PYTHONUNBUFFERED")))
  for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGCHLD):
    signal.signal(sig, signal.SIG_DFL)
  _send(conn, str(os.getpid()).encode())

  def _watch() -> None:  # the client went away (killed): so does the command
    while conn.recv(1):
      pass
    os.kill(os.getpid(), signal.SIGKILL)

  threading.Thread(target=_watch, daemon=True).start()
  args = req["argv"]
  code = 0
  try:
    if args[:1] == ["-c"]:
      sys.argv = ["-c", *args[2:]]
      sys.path[0] = ""
      exec(compile(args[1], "<string>", "exec"), {"__name__": "__main__", "__builtins__": __builtins__})
    elif args[:1] == ["-m"]:
      sys.argv = [args[1], *args[2:]]
      sys.path[0] = req["cwd"]
      runpy.run_module(args[1], run_name="__main__", alter_sys=True)
    else:
      sys.argv = list(args)
      sys.path[0] = os.path.dirname(os.path.abspath(args[0]))
      runpy.run_path(args[0], run_name="__main__")
  except SystemExit as e:
    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    if not isinstance(e.code, int) and e.code is not None:
      print(e.code, file=sys.stderr)
  except BaseException:
    traceback.print_exc()
    code = 1
  try:
    sys.stdout.flush()
    sys.stderr.flush()
    _send(conn, str(code).encode())
  finally:
    os._exit(code)


def serve(path: str, preload: str | None = None) -> None:
  """Import, then serve on the socket ``path`` forever. ``preload``: a comma-separated list of modules
  instead of PRELOAD ("": none; default: the WARM_PYTHON_PRELOAD variable, else PRELOAD)."""
  import importlib

  preload = os.environ.get("WARM_PYTHON_PRELOAD") if preload is None else preload
  for name in PRELOAD if preload is None else [n for n in preload.split(",") if n]:
    importlib.import_module(name)
  _hash_warp_modules()
  signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # forks are reaped by the kernel
  srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
  srv.bind(path + ".tmp")
  os.replace(path + ".tmp", path)  # the socket appears when the server is ready
  srv.listen(16)
  while True:
    conn, _ = srv.accept()
    msg, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
    rest = _recv_exact(conn, struct.unpack("!I", msg[:4])[0] - len(msg) + 4) if len(msg) >= 4 else None
    if rest is None or len(fds) != 3:  # a client that went away mid-request
      for fd in fds:
        os.close(fd)
      conn.close()
      continue
    data = msg[4:] + rest
    sys.stdout.flush()
    sys.stderr.flush()
    if os.fork() == 0:
      srv.close()
      _command(conn, fds, json.loads(data))
    for fd in fds:
      os.close(fd)
    conn.close()


def start(sock: Path, env: dict[str, str], timeout_s: float = 300.0) -> subprocess.Popen:
  """Start a server on ``sock`` and wait until it listens (its imports done)."""
  server = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "serve", str(sock)], env=env)
  _wait_listening(sock, server.poll, server.kill, timeout_s, "the warm Python server")
  return server


def _wait_listening(sock: Path, status, kill, timeout_s: float, what: str) -> None:
  """Wait until the server's socket appears; raise if ``status()`` (its exit status, None while it
  runs) says it ended first, or ``kill()`` it after ``timeout_s``."""
  deadline = time.monotonic() + timeout_s
  while not sock.exists():
    code = status()
    if code is not None:
      raise RuntimeError(f"{what} exited with status {code}")
    if time.monotonic() > deadline:
      kill()
      raise RuntimeError(f"{what} did not start in {timeout_s:.0f} s")
    time.sleep(0.05)


def fork(sock: Path, preload: str | None = None, torch_threads: int | None = None, timeout_s: float = 300.0) -> int:
  """Start a server on ``sock`` as a fork of this process and wait until it listens; returns its pid
  (end it with ``stop``). For a pytest worker, which has imported most of PRELOAD to collect the tests:
  the server then skips most of the ~15-20 s of imports a fresh one pays. The fork keeps nothing of the
  worker but its imported modules: its open files are closed (stdio goes to /dev/null; each command gets
  its client's), the objects that exist at the fork are never garbage-collected there (``gc.freeze``,
  so no finalizer of the worker's runs in it), signals are back at their defaults, torch gets
  ``torch_threads`` threads (the worker runs with one), and it dies with the worker
  (``PR_SET_PDEATHSIG``)."""
  import gc

  sys.stdout.flush()
  sys.stderr.flush()
  pid = os.fork()
  if pid == 0:
    try:
      import faulthandler

      faulthandler.disable()  # pytest's writes to a descriptor of the worker's, closed below
      gc.freeze()
      _die_with_parent()
      null = os.open(os.devnull, os.O_RDWR)
      for fd in (0, 1, 2):
        os.dup2(null, fd)
      os.closerange(3, resource.getrlimit(resource.RLIMIT_NOFILE)[0])
      sys.stdin, sys.stdout, sys.stderr = (open(0, closefd=False), open(1, "w", closefd=False), open(2, "w", closefd=False))  # noqa: SIM115
      for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
      if torch_threads and "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(torch_threads)
      serve(str(sock), preload)
    finally:
      os._exit(1)
  _wait_listening(sock, lambda: _status(pid), lambda: stop(pid), timeout_s, "the forked warm Python server")
  return pid


def _status(pid: int) -> int | None:
  """The exit status of child ``pid`` if it has ended (reaping it), else None."""
  done, status = os.waitpid(pid, os.WNOHANG)
  return os.waitstatus_to_exitcode(status) if done == pid else None


def stop(pid: int) -> None:
  """End a server started by ``fork`` (and reap it)."""
  try:
    os.kill(pid, signal.SIGTERM)
    os.waitpid(pid, 0)
  except (ProcessLookupError, ChildProcessError):
    pass


def _die_with_parent() -> None:
  """SIGKILL this process when its parent exits (Linux; elsewhere nothing)."""
  try:
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
  except (OSError, AttributeError):
    pass


def client(sock: Path) -> list[str]:
  """The command line that runs `python ARGS` on the server at ``sock``: append ARGS."""
  return [sys.executable, str(Path(__file__).resolve()), "run", str(sock)]


def ended(pid: int, timeout_s: float = 10.0) -> bool:
  """Whether process ``pid`` is gone within ``timeout_s``: a command whose client was SIGKILLed ends
  itself a moment after the client (its watcher thread), not at the same instant."""
  deadline = time.monotonic() + timeout_s
  while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
    time.sleep(0.05)
  return not Path(f"/proc/{pid}").exists()


def run(path: str, args: list[str]) -> int:
  sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
  sock.connect(path)
  nofile = resource.getrlimit(resource.RLIMIT_NOFILE)
  data = json.dumps({"argv": args, "cwd": os.getcwd(), "env": dict(os.environ), "nofile": nofile}).encode()
  socket.send_fds(sock, [struct.pack("!I", len(data)) + data], [0, 1, 2])
  pid = int(_recv(sock))
  got: list[int] = []

  def forward(signum, _frame) -> None:
    got.append(signum)
    os.kill(pid, signum)

  for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
    signal.signal(sig, forward)
  reply = _recv(sock)
  if reply is None:  # ended by a signal before it could report
    return 128 + (got[-1] if got else signal.SIGKILL)
  return int(reply)


if __name__ == "__main__":
  if len(sys.argv) >= 3 and sys.argv[1] == "serve":
    serve(sys.argv[2])
  elif len(sys.argv) >= 4 and sys.argv[1] == "run":
    sys.exit(run(sys.argv[2], sys.argv[3:]))
  else:
    sys.exit("usage: warm_python.py serve SOCKET | run SOCKET (-m MODULE | -c CODE | FILE) [ARGS...]")
