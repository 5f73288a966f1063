"""Encoder sources: timestamped raw counts of the belt encoder."""

from drivers.encoder.base import EncoderSample, EncoderSource, open_encoder, registry

__all__ = ["EncoderSample", "EncoderSource", "open_encoder", "registry"]
