"""USD scenes to MJCF: ``convert_usd`` and the ``aslam usd2mjcf`` command (docs/usd2mjcf.md)."""

from aslam.usd.config import ConvertConfig, UsdConversionError, UsdConversionWarning
from aslam.usd.convert import ConversionReport, convert_usd

__all__ = ["ConversionReport", "ConvertConfig", "UsdConversionError", "UsdConversionWarning", "convert_usd"]
