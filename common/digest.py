"""Content hashes of files: what identifies a dataset or a model in a checkpoint or a card."""

from __future__ import annotations

import hashlib
import os


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 22) -> str:
    """Return the SHA-256 of a file's bytes, hex, read `chunk` bytes at a time.

    Args:
        path: The file to hash.
        chunk: Bytes read per call [B]; bounds the memory a large dataset needs.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
