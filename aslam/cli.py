"""The ``aslam`` command. Each subcommand is a typed function (tyro) imported on demand."""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import os
import re
import sys

# name -> (module, function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
  "demo": (
    "aslam.demo",
    "demo",
    "The shipped policies beside the frontier explorer in env2 (unseen in training): SLAM maps, trajectories, explored % over time; --gif: an animation.",
  ),
  "bench": ("aslam.bench", "bench", "Benchmarks that print tables (--what sim, slam, accuracy or all; training throughput: aslam train --bench)."),
  "maze2mjcf": ("aslam.scenes.cli", "maze2mjcf", "Maze layout JSON -> MJCF scenes."),
  "procgen": ("aslam.scenes.cli", "procgen", "Procedural layouts (train or held-out test seeds) -> a layout JSON (and MJCF, PNG)."),
  "train": ("aslam.rl.train", "train", "Train an Active-SLAM policy (PPO + GRU, rsl-rl); checkpoints and tensorboard in runs/<name>/."),
  "imitate": (
    "aslam.imitate",
    "imitate",
    "DAgger imitation of the frontier explorer by the map policy (--variant map); writes a checkpoint that aslam train --resume fine-tunes.",
  ),
  "play": ("aslam.eval.play", "play", "Roll out a checkpoint: PNG of the SLAM map with true and estimated trajectories; optional viewer / MP4."),
  "export": ("aslam.rl.export", "export", "Export a checkpoint's recurrent actor to ONNX and TorchScript (hidden state as input/output)."),
  "finetune": ("aslam.bridge.finetune", "finetune", "Fine-tune a trained policy against an external SLAM through the training bridge."),
  "usd2mjcf": ("aslam.usd.cli", "usd2mjcf", "USD scene -> MJCF (+ mesh assets)."),
  "eval": ("aslam.eval.run", "eval", "Evaluate agents (checkpoint, random, frontier) on scenes; write tables and figures."),
  "results": (
    "aslam.eval.results",
    "results",
    "Write the results page (tables beside the paper, curves, maps, training curves) from eval and train folders.",
  ),
  "plot-training": ("aslam.eval.figures", "plot_training", "Plot training curves from a tensorboard run directory."),
  "soak": (
    "aslam.soak",
    "soak",
    "Soak the env with random and full-speed actions (4096 envs, 1e7 env-steps per mode): NaN/Inf, overflow and memory checks.",
  ),
  "validate": ("aslam.validate.report", "validate", "Validate the Warp SLAM against gtsam; write a markdown report."),
  "ros2 explore": (
    "aslam.ros2.explore",
    "explore",
    "The trained explorer as a ROS 2 node: /scan + /odom in, /cmd_vel, /pose, /map, /tf out (no ROS install needed).",
  ),
  "sim ros2": ("aslam.ros2.sim_node", "sim_ros2", "One simulated robot as a ROS 2 robot: /scan, /odom, /tf, /clock out, /cmd_vel in."),
}
"""Two-word names ('ros2 explore') are subcommands: ``aslam ros2 explore --help``."""


def _usage() -> str:
  width = max(len(n) for n in COMMANDS)
  lines = ["usage: aslam COMMAND [--help] [options]", "", "commands:"]
  lines += [f"  {n.ljust(width)}  {h}" for n, (_, _, h) in COMMANDS.items()]
  return "\n".join(lines)


def _is_user_error(e: BaseException) -> bool:
  """Bad flag values, missing / corrupt / foreign files, unwritable outputs, unknown names: aslam
  raises these as ValueError subclasses (UserError, SceneError, CheckpointError, LayoutError, ...),
  the OS as OSError; an exception class may also opt in with ``user_error = True``."""
  return isinstance(e, (ValueError, OSError)) or bool(getattr(type(e), "user_error", False))


def _one_line(e: BaseException) -> str:
  text = " ".join(part.strip() for part in str(e).strip().splitlines() if part.strip())
  return text or type(e).__name__


_BOX = re.compile(r"[\u2500-\u257f]|\x1b\[[0-9;]*m")


def _box_to_line(text: str) -> str:
  """tyro's boxed error message as one line: its title, its first section, and the flags it suggests."""
  sections: list[list[str]] = [[]]
  title = ""
  for raw in text.splitlines():
    raw = re.sub(r"\x1b\[[0-9;]*m", "", raw)
    if raw.lstrip().startswith("\u256d"):  # top border: the title
      title = " ".join(_BOX.sub(" ", raw).split())
      continue
    if re.fullmatch(r"[\s\u2502\u2500\u2570\u256f]*", raw):  # separator or bottom border
      sections.append([])
      continue
    line = " ".join(_BOX.sub(" ", raw).split())
    if line and not line.startswith("usage:"):
      sections[-1].append(line)
  sections = [sec for sec in sections if sec]
  if not sections:
    return title or "bad arguments"
  msg = " ".join(sections[0])
  for sec in sections[1:]:
    if sec[0].startswith("Perhaps you meant"):
      flags = [ln.split()[0] for ln in sec[1:] if ln.startswith("-")]
      if flags:
        msg += f" (perhaps you meant {', '.join(flags)})"
  return f"{title}: {msg}" if title and not msg.lower().startswith(title.lower()) else msg


def _parse(tyro, fn, rest: list[str], name: str, help_text: str, debug: bool) -> tuple[tuple, dict]:
  """Parses the command line for ``fn`` without calling it (so that its own output and errors are
  not mixed with the parser's). A parser error (bad value, unknown flag, a config check) is printed
  as one line, exit status 2; ``--help`` prints as usual."""
  captured: dict = {}

  @functools.wraps(fn)
  def record(*args, **kwargs):
    captured["call"] = (args, kwargs)

  err = io.StringIO()
  try:
    with contextlib.redirect_stderr(err):
      tyro.cli(record, args=rest, prog=f"aslam {name}", description=help_text)
  except SystemExit as e:
    text = err.getvalue()
    if e.code in (0, None) or debug:
      sys.stderr.write(text)
      raise
    print(f"aslam {name}: error: {_box_to_line(text)} (see aslam {name} --help)", file=sys.stderr)
    raise SystemExit(2) from None
  sys.stderr.write(err.getvalue())  # warnings of the parser
  return captured["call"]


def main(argv: list[str] | None = None) -> None:
  """Runs one command (``_run``); output piped into a reader that closed early (``aslam ... | head``)
  ends quietly with status 141, as a shell pipeline would."""
  try:
    _run(argv)
  except BrokenPipeError:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
    raise SystemExit(141) from None


def _run(argv: list[str] | None = None) -> None:
  """Runs one command. A user error ends with one line on stderr naming the problem and exit
  status 2 (no traceback; ``--debug`` anywhere on the line, or ASLAM_DEBUG=1, shows it); Ctrl-C
  ends with status 130, SIGTERM with 143, outputs in progress removed."""
  argv = list(sys.argv[1:] if argv is None else argv)
  debug = "--debug" in argv or os.environ.get("ASLAM_DEBUG", "") not in ("", "0")
  argv = [a for a in argv if a != "--debug"]
  if not argv or argv[0] in ("-h", "--help", "help"):
    print(_usage())
    return
  name, rest = argv[0], argv[1:]
  if rest and f"{name} {rest[0]}" in COMMANDS:
    name, rest = f"{name} {rest[0]}", rest[1:]
  if name not in COMMANDS:
    print(f"aslam: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
    raise SystemExit(2)
  import tyro

  from aslam.safety import terminate_raises

  module, func, help_text = COMMANDS[name]
  try:
    with terminate_raises():
      fn = getattr(importlib.import_module(module), func)
      args, kwargs = _parse(tyro, fn, rest, name, help_text, debug)
      fn(*args, **kwargs)
  except KeyboardInterrupt:
    if debug:
      raise
    print(f"aslam {name}: interrupted", file=sys.stderr)
    raise SystemExit(130) from None
  except SystemExit as e:
    if isinstance(e.code, str):  # raise SystemExit("message"): a user error
      if debug:
        raise
      print(_one_line(e), file=sys.stderr)
      raise SystemExit(2) from None
    raise
  except Exception as e:
    if debug or not _is_user_error(e):
      raise
    print(f"aslam {name}: error: {_one_line(e)}", file=sys.stderr)
    raise SystemExit(2) from None


if __name__ == "__main__":
  main()
