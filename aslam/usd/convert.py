"""``convert_usd``: a USD stage to an MJCF scene plus its mesh folder, written all-or-nothing.

The output is ``OUTPUT.xml`` and, when the scene has meshes, ``OUTPUT_assets/*.obj`` beside
it (referenced through a relative ``meshdir``, so the file loads from any working folder).
Everything is written into a temporary folder next to the output, compiled with MuJoCo (and
optionally loaded by MJWarp), and only then moved into place: a failure, Ctrl-C or SIGTERM
leaves any previous output untouched and no partial files behind. The staging folder's name
carries the converter's process id (``.<stem>.usd2mjcf.<pid>.*``); a run killed with SIGKILL
cannot remove it, so every conversion first removes such folders of processes that no longer run.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from aslam.safety import check_writable, pid_alive, terminate_raises
from aslam.usd.config import ConvertConfig, Diagnostics, UsdConversionError
from aslam.usd.mjcf import SceneBuilder, build_xml, obj_text
from aslam.usd.stage import read_stage

__all__ = ["ConversionReport", "convert_usd", "clean_stale_staging", "ASSETS_MARKER"]

ASSETS_MARKER = ".usd2mjcf"
"""File that marks a mesh folder as written by the converter (only such folders are replaced)."""


@dataclass
class ConversionReport:
  output: Path
  assets_dir: Path | None
  geoms: dict[str, int] = field(default_factory=dict)
  """Geom count per class (usd_solid, usd_visual, usd_collision, usd_ground)."""
  geom_types: dict[str, int] = field(default_factory=dict)
  meshes: int = 0
  spawn_sites: int = 0
  hidden_skipped: int = 0
  warnings: list[str] = field(default_factory=list)
  bytes: int = 0
  meters_per_unit: float = 1.0
  up_axis: str = "Z"

  def summary(self) -> str:
    cls = ", ".join(f"{k} {v}" for k, v in sorted(self.geoms.items()))
    typ = ", ".join(f"{k} {v}" for k, v in sorted(self.geom_types.items()))
    where = f" + {self.assets_dir}" if self.assets_dir else ""
    return (
      f"wrote {self.output}{where} ({self.bytes / 1024:.1f} KiB): {sum(self.geoms.values())} geoms ({cls}; {typ}), "
      f"{self.meshes} mesh assets, {self.spawn_sites} spawn sites; stage units {self.meters_per_unit:g} m, up {self.up_axis}; "
      f"{len(self.warnings)} warnings"
    )


def _check_paths(src: Path, out: Path) -> Path:
  if out.suffix.lower() != ".xml":
    raise UsdConversionError(f"output must be an .xml file, got {out}")
  if out.exists() and out.is_dir():
    raise UsdConversionError(f"output {out} is a folder")
  if src.exists() and out.resolve() == src.resolve():
    raise UsdConversionError(f"output {out} would overwrite the input")
  assets = out.with_name(f"{out.stem}_assets")
  if assets.exists() and not (assets / ASSETS_MARKER).exists():
    raise UsdConversionError(f"{assets} exists and was not written by usd2mjcf; refusing to replace it (move it away)")
  return assets


def _verify(xml: Path, mjwarp: bool) -> None:
  import mujoco

  try:
    model = mujoco.MjModel.from_xml_path(str(xml))
  except ValueError as e:
    raise UsdConversionError(f"generated MJCF does not compile in MuJoCo: {e}") from None
  if mjwarp:
    import mujoco_warp as mjw
    import warp as wp

    wp.init()
    try:
      with wp.ScopedDevice("cpu"):
        mjw.put_model(model)
    except Exception as e:
      raise UsdConversionError(f"generated MJCF does not load in MJWarp: {type(e).__name__}: {e}") from None


def convert_usd(input: str | Path, output: str | Path, cfg: ConvertConfig | None = None) -> ConversionReport:
  """Converts a USD file (.usd, .usda, .usdc, .usdz) to ``output`` (.xml) and its mesh folder.

  Args:
    input: the USD file; its references, payloads and sublayers are composed.
    output: the MJCF file to write; meshes go to ``<output stem>_assets/`` beside it.
    cfg: conversion options (default ``ConvertConfig()``).

  Returns:
    A report: what was written, geom counts, warnings.

  Raises UsdConversionError naming the file or prim path on input that cannot be converted
  faithfully; emits UsdConversionWarning (collected in the report) for what is skipped.
  """
  cfg = cfg or ConvertConfig()
  cfg.validate()
  src, out = Path(input).expanduser(), Path(output).expanduser()
  assets = _check_paths(src, out)
  check_writable(out, "output", is_file=True)
  diag = Diagnostics(cfg.strict)
  scene = read_stage(src, cfg, diag)
  builder = SceneBuilder(cfg, diag)
  for shape in scene.shapes:
    builder.add(shape)
  builder.add_floor_if_missing()
  spawns = scene.spawns + [(f"spawn_cfg{k}", tuple(float(v) for v in r)) for k, r in enumerate(cfg.spawn)]
  if not builder.geoms:
    raise UsdConversionError(f"{src}: no convertible geometry found ({scene.hidden_skipped} hidden prims skipped)")
  meshes = list(builder.meshes.values())
  meshdir = assets.name if meshes else None
  text = build_xml(cfg.model_name or out.stem, src.name, builder.geoms, meshes, spawns, meshdir)
  created = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
  out.parent.mkdir(parents=True, exist_ok=True)
  clean_stale_staging(out.parent)
  tmp = Path(tempfile.mkdtemp(prefix=f".{out.stem}.usd2mjcf.{os.getpid()}.", dir=out.parent))
  try:
    with terminate_raises():
      size = _stage_files(tmp, out.name, text, meshes, meshdir)
      _verify(tmp / out.name, cfg.verify_mjwarp)
      _commit(tmp, out, assets, meshdir is not None)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    for p in created:  # innermost first: folders this call made, if still empty
      if p.exists() and not any(p.iterdir()):
        p.rmdir()
    raise
  shutil.rmtree(tmp, ignore_errors=True)
  return ConversionReport(
    output=out,
    assets_dir=assets if meshes else None,
    geoms=dict(Counter(g.cls for g in builder.geoms)),
    geom_types=dict(Counter(g.type for g in builder.geoms)),
    meshes=len(meshes),
    spawn_sites=len(spawns),
    hidden_skipped=scene.hidden_skipped,
    warnings=list(diag.messages),
    bytes=size,
    meters_per_unit=scene.meters_per_unit,
    up_axis=scene.up_axis,
  )


_STAGING = re.compile(r"^\..*\.usd2mjcf\.(\d+)\.[^/]*$")


def clean_stale_staging(folder: Path) -> list[Path]:
  """Removes staging folders (``.<stem>.usd2mjcf.<pid>.*``) in ``folder`` left by conversions whose
  process no longer runs (killed with SIGKILL); returns them."""
  removed = []
  if not folder.is_dir():
    return removed
  for p in folder.iterdir():
    m = _STAGING.match(p.name)
    if m and p.is_dir() and not p.is_symlink() and not pid_alive(int(m.group(1))):
      shutil.rmtree(p, ignore_errors=True)
      removed.append(p)
  return removed


def _stage_files(tmp: Path, xml_name: str, text: str, meshes: list, meshdir: str | None) -> int:
  """Writes the XML and meshes into the temporary folder; returns the bytes written."""
  (tmp / xml_name).write_text(text)
  size = len(text.encode())
  if meshdir:
    d = tmp / meshdir
    d.mkdir()
    (d / ASSETS_MARKER).write_text("mesh assets written by aslam usd2mjcf; this folder is replaced on reconversion\n")
    for m in meshes:
      body = obj_text(m)
      (d / m.file).write_text(body)
      size += len(body.encode())
  return size


def _commit(tmp: Path, out: Path, assets: Path, has_meshes: bool) -> None:
  """Moves the staged files into place: the mesh folder first, then the XML (one rename each)."""
  previous = tmp / "previous_assets"
  if assets.exists():
    os.replace(assets, previous)
  try:
    if has_meshes:
      os.replace(tmp / assets.name, assets)
    os.replace(tmp / out.name, out)
  except OSError:
    if previous.exists() and not assets.exists():
      os.replace(previous, assets)
    raise
