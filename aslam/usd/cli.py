"""CLI of the USD converter: ``aslam usd2mjcf INPUT -o OUTPUT.xml``."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Annotated

import tyro

from aslam.usd.config import ConvertConfig, UsdConversionError, UsdConversionWarning
from aslam.usd.convert import convert_usd

_DEFAULTS = ConvertConfig()


def usd2mjcf(
  input: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="INPUT")],
  output: Annotated[Path, tyro.conf.arg(aliases=["-o"])],
  config: Annotated[ConvertConfig, tyro.conf.arg(name="")] = _DEFAULTS,
) -> None:
  """Converts a USD scene (.usd, .usda, .usdc, .usdz) to an MJCF scene plus mesh assets beside it.

  Args:
    input: the USD file (its references and payloads are composed).
    output: the MJCF file to write; meshes go to OUTPUT_assets/ next to it.
    config: conversion options.
  """
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", UsdConversionWarning)
    try:
      report = convert_usd(input, output, config)
    except UsdConversionError as e:
      _print_warnings(caught)
      raise SystemExit(f"usd2mjcf: error: {e}") from None
  _print_warnings(caught)
  print(report.summary())


def _print_warnings(caught: list[warnings.WarningMessage]) -> None:
  for w in caught:
    kind = "warning" if issubclass(w.category, UsdConversionWarning) else w.category.__name__
    print(f"{kind}: {w.message}", file=sys.stderr)
