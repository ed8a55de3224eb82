"""Latent cache keyed by (checkpoint, global frame index), so that a resumed run does not re-encode.

Encoding every past frame with the policy at each task boundary is the miner's other large cost (paper,
Limitations). The latents of a frame depend only on the policy weights and the frame, so they are stored
under a *checkpoint id* (any string that changes whenever the weights do: :func:`policy_fingerprint`
hashes them) and the frame's global index. A different checkpoint id is a different cache directory: a
stale latent can never be served.

Layout: ``<root>/<slug>-<sha256(checkpoint_id)[:16]>/`` holds ``meta.json`` (the id and latent dim) and
shards ``shard_00000.indices.npy`` / ``shard_00000.latents.npy``, each written to a temporary name and
renamed, so that a run killed mid-write leaves no half shard. Latent shards are memory-mapped on read.

Only one process should write (the main rank): the trainer looks up on every rank, encodes the misses
sharded over ranks, gathers, and lets the main process :meth:`LatentCache.put` them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


def policy_fingerprint(module: Any, extra: str = "") -> str:
    """A checkpoint id from the weights themselves: sha256 over every state-dict tensor (name, dtype, bytes).

    ``extra`` is mixed in for anything else the latents depend on (e.g. the adapter's settings). Costs one
    pass over the weights (a 4 M-parameter policy: milliseconds).
    """
    import torch

    h = hashlib.sha256(extra.encode())
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        if isinstance(tensor, torch.Tensor):
            t = tensor.detach().cpu().contiguous()
            h.update(str(t.dtype).encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()


class LatentCache:
    """Latents of frames under one checkpoint, on disk.

    Args:
        root: directory of all caches (e.g. ``<run output dir>/latent_cache``).
        checkpoint_id: identifies the weights that produced the latents (see :func:`policy_fingerprint`).
        dim: latent size; checked against stored latents (None: taken from the first shard).
    """

    def __init__(self, root: str | Path, checkpoint_id: str, *, dim: int | None = None) -> None:
        if not checkpoint_id:
            raise ValueError("checkpoint_id must be a non-empty string identifying the policy weights.")
        self.checkpoint_id = str(checkpoint_id)
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.checkpoint_id)[:40].strip("_") or "ckpt"
        digest = hashlib.sha256(self.checkpoint_id.encode()).hexdigest()[:16]
        self.dir = Path(root) / f"{slug}-{digest}"
        self.dim = dim
        self.hits = 0
        self.misses = 0
        self._keys: np.ndarray | None = None  # sorted global indices
        self._where: np.ndarray | None = None  # (n, 2) shard number, row, aligned with _keys
        self._shards: list[np.ndarray] = []
        meta = self.dir / "meta.json"
        if meta.exists():
            stored = json.loads(meta.read_text())
            if stored.get("checkpoint_id") != self.checkpoint_id:
                raise ValueError(
                    f"latent cache {self.dir} belongs to checkpoint {stored.get('checkpoint_id')!r}, not "
                    f"{self.checkpoint_id!r} (hash collision or a copied directory); delete it."
                )
            if self.dim is not None and stored.get("dim") not in (None, self.dim):
                raise ValueError(
                    f"latent cache {self.dir} holds {stored['dim']}-d latents but dim={self.dim} was asked; "
                    "the encoder changed without the checkpoint id: include its settings in the id."
                )
            self.dim = stored.get("dim", self.dim)

    # ---------------------------------------------------------------------------------------------
    def _shard_paths(self) -> list[tuple[Path, Path]]:
        out = []
        for p in sorted(self.dir.glob("shard_*.indices.npy")):
            lat = p.with_name(p.name.replace(".indices.npy", ".latents.npy"))
            if lat.exists():
                out.append((p, lat))
        return out

    def _load(self) -> None:
        if self._keys is not None:
            return
        keys, where, self._shards = [], [], []
        for ip, lp in self._shard_paths():
            idx = np.load(ip)
            lat = np.load(lp, mmap_mode="r")
            if lat.shape[0] != idx.shape[0]:
                logger.warning("latent cache shard %s is inconsistent; ignored", lp)
                continue
            self._shards.append(lat)
            keys.append(idx.astype(np.int64))
            where.append(np.stack([np.full(len(idx), len(self._shards) - 1), np.arange(len(idx))], 1))
        if keys:
            k = np.concatenate(keys)
            w = np.concatenate(where)
            order = np.argsort(k, kind="stable")
            self._keys, self._where = k[order], w[order]
        else:
            self._keys, self._where = np.empty(0, np.int64), np.empty((0, 2), np.int64)

    def __len__(self) -> int:
        self._load()
        return int(len(self._keys))

    def lookup(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(found mask, latents of the found frames in ``indices`` order) for global frame ``indices``."""
        self._load()
        idx = np.asarray(indices, dtype=np.int64)
        pos = np.searchsorted(self._keys, idx)
        pos_c = np.minimum(pos, max(len(self._keys) - 1, 0))
        found = (
            (pos < len(self._keys)) & (self._keys[pos_c] == idx)
            if len(self._keys)
            else np.zeros(len(idx), bool)
        )
        dim = self.dim or 0
        out = np.empty((int(found.sum()), dim), dtype=np.float32)
        if found.any():
            w = self._where[pos_c[found]]
            for s in np.unique(w[:, 0]):
                sel = w[:, 0] == s
                out[sel] = self._shards[int(s)][w[sel, 1]]
        return found, out

    def put(self, indices: np.ndarray, latents: np.ndarray) -> None:
        """Store latents of global frame ``indices`` (a new shard; frames already cached are skipped)."""
        idx = np.asarray(indices, dtype=np.int64)
        lat = np.asarray(latents, dtype=np.float32)
        if lat.ndim != 2 or lat.shape[0] != idx.shape[0]:
            raise ValueError(f"latents {lat.shape} must be (len(indices)={len(idx)}, dim).")
        if self.dim is not None and lat.shape[1] != self.dim:
            raise ValueError(f"latents have dim {lat.shape[1]}, the cache holds {self.dim}-d latents.")
        found, _ = self.lookup(idx)
        idx, lat = idx[~found], lat[~found]
        if len(idx) == 0:
            return
        self.dim = int(lat.shape[1])
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "meta.json"
        if not meta.exists():
            tmp = meta.with_suffix(".tmp")
            tmp.write_text(json.dumps({"checkpoint_id": self.checkpoint_id, "dim": self.dim}))
            os.replace(tmp, meta)
        n = len(self._shard_paths())
        base = self.dir / f"shard_{n:05d}"
        for suffix, arr in ((".latents.npy", lat), (".indices.npy", idx)):  # indices last: marks complete
            tmp = base.with_name(base.name + suffix + ".tmp")
            with open(tmp, "wb") as f:
                np.save(f, arr)
            os.replace(tmp, base.with_name(base.name + suffix))
        self._keys = None  # reload lazily

    def encode(
        self, indices: np.ndarray, encode_fn: Callable[[np.ndarray], np.ndarray], *, write: bool = True
    ) -> np.ndarray:
        """Latents of every frame in ``indices``: cached ones read, the others ``encode_fn(missing)``.

        ``encode_fn`` receives the missing global indices (in ``indices`` order) and returns their
        (n, dim) latents; with ``write`` they are stored (pass ``write=False`` on non-main ranks).
        """
        idx = np.asarray(indices, dtype=np.int64)
        found, cached = self.lookup(idx)
        self.hits += int(found.sum())
        self.misses += int((~found).sum())
        missing = idx[~found]
        fresh = np.asarray(encode_fn(missing), dtype=np.float32) if len(missing) else None
        dim = cached.shape[1] if found.any() else fresh.shape[1]
        out = np.empty((len(idx), dim), dtype=np.float32)
        if found.any():
            out[found] = cached
        if fresh is not None:
            out[~found] = fresh
            if write:
                self.put(missing, fresh)
        logger.info(
            "latent cache %s: %d hit(s), %d encoded", self.dir.name, int(found.sum()), int(len(missing))
        )
        return out
