"""Operators from timeline to manifests: Sample_f, Valid_m, contracts, writing, hashing, verifying."""

DEFAULT_CHUNK_FRAMES = 16_384
"""Frames per whole-scene chunk (about one timeline row group): a build's memory is bounded by a chunk.

Here, in the package's light ``__init__``, so the CLI declares ``--chunk-frames`` with it
without importing the builder at start-up."""
