"""The frozen all-MiniLM-L6-v2 sentence encoder, with embeddings cached per sentence text.

Encoding 87k sentences takes minutes on two CPU cores, and the model never changes, so each
text is encoded once per store: vectors are kept in the store's cache
(``training.runs.sentence_vectors_dir``, one folder per model) as shards (``keys``: SHA-256 of
the text as (n, 32) bytes, ``vectors``: unit-norm float32), each written atomically; a second
run over the same sentences encodes nothing. Loading the model (torch and transformers) costs
seconds, so it happens only when some text is missing from the cache.
"""
from __future__ import annotations

import hashlib
import io
import os
import uuid
from pathlib import Path

import numpy as np

from training.language.text import MINILM, minilm_dir

DIM = 384


def text_key(text: str) -> bytes:
    return hashlib.sha256(text.encode("utf-8")).digest()


class SentenceVectors:
    """Cached MiniLM sentence embeddings under ``root`` (``None``: no cache, encode always)."""

    def __init__(self, root: str | Path | None, batch_size: int = 64, progress: bool = True):
        self.root = Path(root) / MINILM if root is not None else None
        self.batch_size = batch_size
        self.progress = progress
        self.encoded = 0          # texts encoded by the model in this object's lifetime
        self._vectors: dict[bytes, np.ndarray] | None = None
        self._model = None

    def _load_cache(self) -> dict[bytes, np.ndarray]:
        if self._vectors is None:
            self._vectors = {}
            if self.root is not None and self.root.exists():
                for shard in sorted(self.root.glob("shard-*.npz")):
                    try:
                        with np.load(shard) as z:
                            keys, vecs = z["keys"], z["vectors"]
                    except (OSError, ValueError, KeyError):
                        continue  # a damaged shard is ignored; its texts are encoded again
                    for k, v in zip(keys, vecs):
                        self._vectors[k.tobytes()] = v
        return self._vectors

    def model(self):
        if self._model is None:
            os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
            os.environ.setdefault("HF_HUB_OFFLINE", "1")
            from sentence_transformers import SentenceTransformer
            from transformers.utils import logging as hf_logging
            hf_logging.disable_progress_bar()  # one bar per stage: ours, over the sentences
            self._model = SentenceTransformer(str(minilm_dir()), device="cpu")
        return self._model

    def encode(self, texts: list[str]) -> np.ndarray:
        """(n, 384) unit-norm embeddings, from the cache where possible."""
        cache = self._load_cache()
        keys = [text_key(t) for t in texts]
        missing = list(dict.fromkeys(k for k in keys if k not in cache))
        if missing:
            by_key = dict(zip(keys, texts))
            todo = [by_key[k] for k in missing]
            vecs = self._encode_with_model(todo)
            for k, v in zip(missing, vecs):
                cache[k] = v
            self.encoded += len(todo)
            self._write_shard(missing, vecs)
        if not texts:
            return np.zeros((0, DIM), np.float32)
        return np.stack([cache[k] for k in keys]).astype(np.float32, copy=False)

    def _encode_with_model(self, texts: list[str]) -> np.ndarray:
        from dataset.core.progress import Progress
        model = self.model()
        out = []
        with Progress(len(texts), "MiniLM sentences", "text", enabled=self.progress) as bar:
            for i in range(0, len(texts), self.batch_size):
                chunk = texts[i:i + self.batch_size]
                out.append(model.encode(chunk, batch_size=self.batch_size,
                                        normalize_embeddings=True, show_progress_bar=False,
                                        convert_to_numpy=True))
                bar.update(len(chunk))
        return np.concatenate(out).astype(np.float32)

    def _write_shard(self, keys: list[bytes], vecs: np.ndarray) -> None:
        if self.root is None:
            return
        from dataset.core.store import atomic_write_bytes
        buf = io.BytesIO()
        keys_u8 = np.frombuffer(b"".join(keys), dtype=np.uint8).reshape(len(keys), 32)
        np.savez(buf, keys=keys_u8, vectors=vecs.astype(np.float32))
        atomic_write_bytes(self.root / f"shard-{uuid.uuid4().hex}.npz", buf.getvalue())
