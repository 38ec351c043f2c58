"""tests/warm_python.py, the CLI tests' warm `PY`: a command in a fork behaves as `python ARGS`, on a
server started as its own process (``start``) and on one forked from the test process (``fork``, what
the ``warm_python`` fixture runs in a pytest-xdist worker)."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
import warm_python as wpy


@pytest.fixture(scope="module", params=[pytest.param("started", marks=pytest.mark.slow), "forked"])  # make test-fast: the fork
def client(request, tmp_path_factory):
  sock = tmp_path_factory.mktemp("wp") / "s.sock"
  if request.param == "forked":
    pid = wpy.fork(sock, preload="json", timeout_s=60)
    yield wpy.client(sock)
    wpy.stop(pid)
    assert wpy.ended(pid)
    return
  server = wpy.start(sock, {**os.environ, "WARM_PYTHON_PRELOAD": "json"}, timeout_s=60)
  yield wpy.client(sock)
  server.terminate()
  server.wait(timeout=10)


def test_a_forked_server_holds_none_of_the_test_process_files(tmp_path):
  """The fork closes what it inherited (a pytest-xdist worker's pipes to its controller among them):
  a file the test process holds open is not open in the server."""
  held = open(tmp_path / "held", "w")  # noqa: SIM115
  sock = tmp_path / "s.sock"
  pid = wpy.fork(sock, preload="", timeout_s=60)
  try:
    names = {os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")}
    assert str(tmp_path / "held") not in names, names
    assert os.readlink(f"/proc/self/fd/{held.fileno()}") == str(tmp_path / "held")  # the test process does hold it
  finally:
    wpy.stop(pid)
    held.close()


def test_argv_cwd_env_stdio_and_status_are_the_clients(client, tmp_path):
  code = "import os, sys; print(sys.argv, os.getcwd(), os.environ['WP_X']); print('err', file=sys.stderr); sys.exit(int(sys.argv[1]))"
  r = subprocess.run([*client, "-c", code, "7"], cwd=tmp_path, env={**os.environ, "WP_X": "x1"}, capture_output=True, text=True, timeout=30)
  assert r.returncode == 7 and r.stdout.strip() == f"['-c', '7'] {tmp_path} x1" and r.stderr.strip() == "err"
  script = tmp_path / "s.py"
  script.write_text("import sys\nprint(__name__, sys.argv[1:], sys.path[0])\nraise RuntimeError('boom')\n")
  r = subprocess.run([*client, str(script), "a"], cwd=tmp_path, capture_output=True, text=True, timeout=30)
  assert r.returncode == 1 and r.stdout.strip() == f"__main__ ['a'] {tmp_path}" and "RuntimeError: boom" in r.stderr
  (tmp_path / "wpmod.py").write_text("import sys\nprint(__name__, sys.argv[1:])\n")
  r = subprocess.run([*client, "-m", "wpmod", "b"], cwd=tmp_path, capture_output=True, text=True, timeout=30)
  assert r.returncode == 0 and r.stdout.strip() == "__main__ ['b']"


def test_sigterm_reaches_the_command_and_a_killed_client_takes_it_along(client, tmp_path):
  mark = tmp_path / "pid"
  code = f"import os, time; open({str(mark)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
  p = subprocess.Popen([*client, "-c", code])
  while not mark.exists() or not mark.read_text():
    time.sleep(0.05)
  p.send_signal(signal.SIGTERM)
  assert p.wait(timeout=10) == 128 + signal.SIGTERM
  mark.unlink()
  p = subprocess.Popen([*client, "-c", code])
  while not mark.exists() or not mark.read_text():
    time.sleep(0.05)
  child = int(mark.read_text())
  p.kill()  # SIGKILL cannot be forwarded: the command notices its client is gone
  p.wait(timeout=10)
  assert wpy.ended(child), "the command outlived its killed client"


def test_the_open_file_limit_is_the_clients(client):
  import resource

  code = "import resource; print(*resource.getrlimit(resource.RLIMIT_NOFILE))"
  r = subprocess.run(
    [*client, "-c", code], capture_output=True, text=True, timeout=30, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (200, 300))
  )
  assert r.returncode == 0 and r.stdout.split() == ["200", "300"], r.stdout + r.stderr
