"""Source-format readers. Each module knows one format and yields :class:`raydata.store.Episode`.

A converter is any object with the :class:`converters.base.Converter` interface. Built-in ones are
listed in :mod:`converters.registry`; third parties register theirs under the ``raydata.converters``
entry-point group (the entry point names a zero-argument callable returning a converter).
"""

from converters.base import Converter, ConvertOptions, FrameStream, Source, close_frames
from converters.registry import available_converters, converter_for, converter_named

__all__ = ["ConvertOptions", "Converter", "FrameStream", "Source", "close_frames", "available_converters",
           "converter_for", "converter_named"]
