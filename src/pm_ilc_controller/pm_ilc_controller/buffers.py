"""Per-iteration learning buffers of (5)-(6): u_ilc[k] and theta_hat[k], k = 0..N-1.

Saved as a NumPy ``.npz`` archive that also carries the scenario the buffers
belong to, the iteration count, a format version and a SHA-256 over all of it.
A save is atomic: the archive is written to a temporary file in the same
folder, flushed and fsync'ed, then renamed over the target (``os.replace``)
and the folder fsync'ed -- a crash at any point leaves either the old file or
the new one, never half a file.  :meth:`LearningBuffers.load` refuses a file
whose checksum, shapes or scenario do not match, naming what is wrong.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LearningBuffers", "BufferFileError", "FORMAT_VERSION"]

FORMAT_VERSION = 1


class BufferFileError(ValueError):
    """A learning-buffer file that cannot be loaded, or does not fit."""


@dataclass(frozen=True)
class LearningBuffers:
    """u_ilc of shape (..., N) in kPa and theta_hat of shape (..., N, 2).

    ``theta_hat[..., k, :]`` estimates ``theta(t_k) = [-K(t_k), -B(t_k)]`` (3).
    ``iteration`` is the number of finished iterations these buffers result
    from (0 for the initial zeros).  ``scenario_yaml`` is the full scenario.
    """

    u_ilc: np.ndarray
    theta_hat: np.ndarray
    iteration: int = 0
    scenario_yaml: str = ""

    def __post_init__(self) -> None:
        u = np.array(self.u_ilc, dtype=float)
        th = np.array(self.theta_hat, dtype=float)
        if u.ndim < 1 or th.shape != u.shape + (2,):
            raise BufferFileError(f"u_ilc has shape {u.shape} and theta_hat {th.shape}; "
                                  "theta_hat must be u_ilc's shape + (2,)")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(th))):
            raise BufferFileError("learning buffers hold non-finite values")
        if int(self.iteration) != self.iteration or self.iteration < 0:
            raise BufferFileError(f"iteration = {self.iteration!r} must be a whole number >= 0")
        u.setflags(write=False)
        th.setflags(write=False)
        object.__setattr__(self, "u_ilc", u)
        object.__setattr__(self, "theta_hat", th)
        object.__setattr__(self, "iteration", int(self.iteration))

    @classmethod
    def zeros(cls, samples: int, batch_shape: tuple[int, ...] = (),
              scenario_yaml: str = "") -> LearningBuffers:
        """u_ilc_0 = 0, theta_hat_0 = 0: the initial learning state."""
        return cls(np.zeros(tuple(batch_shape) + (samples,)),
                   np.zeros(tuple(batch_shape) + (samples, 2)), 0, scenario_yaml)

    @property
    def samples(self) -> int:
        return int(self.u_ilc.shape[-1])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.u_ilc.shape[:-1])

    def with_scenario(self, scenario_yaml: str) -> LearningBuffers:
        return LearningBuffers(self.u_ilc, self.theta_hat, self.iteration, scenario_yaml)

    def equals(self, other: LearningBuffers) -> bool:
        """Bit-for-bit equality of values, iteration and scenario."""
        return (self.iteration == other.iteration and self.scenario_yaml == other.scenario_yaml
                and self.u_ilc.shape == other.u_ilc.shape
                and self.u_ilc.tobytes() == other.u_ilc.tobytes()
                and self.theta_hat.tobytes() == other.theta_hat.tobytes())

    # -- files --------------------------------------------------------------
    def sha256(self) -> str:
        """Return the SHA-256 a saved file stores.

        It covers the values bit for bit, the iteration and the scenario.
        """
        return self._digest()

    def _digest(self) -> str:
        h = hashlib.sha256()
        h.update(str(FORMAT_VERSION).encode())
        h.update(str(self.iteration).encode())
        h.update(repr(self.u_ilc.shape).encode())
        h.update(np.ascontiguousarray(self.u_ilc, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.theta_hat, dtype="<f8").tobytes())
        h.update(self.scenario_yaml.encode())
        return h.hexdigest()

    def save(self, path: str | Path) -> Path:
        """Write atomically to ``path`` (``.npz``); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format_version": FORMAT_VERSION, "iteration": self.iteration,
                "sha256": self._digest()}
        payload = io.BytesIO()
        np.savez(payload,
                 u_ilc=np.ascontiguousarray(self.u_ilc, dtype="<f8"),
                 theta_hat=np.ascontiguousarray(self.theta_hat, dtype="<f8"),
                 scenario_yaml=np.frombuffer(self.scenario_yaml.encode(), dtype=np.uint8),
                 meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(payload.getbuffer())
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp_name, path)
        except BaseException:
            try:
                os.unlink(tmp_name)
            except FileNotFoundError:
                pass
            raise
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return path

    @classmethod
    def load(cls, path: str | Path, expected_scenario_yaml: str | None = None,
             expected_samples: int | None = None) -> LearningBuffers:
        """Read a file written by :meth:`save`, verifying it whole."""
        path = Path(path)
        if not path.is_file():
            raise BufferFileError(f"learning-buffer file '{path}' does not exist")
        try:
            loaded = np.load(path, allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise BufferFileError(f"'{path}' is a single .npy array, not a learning-buffer "
                                      "(.npz) file")
            with loaded as data:
                names = set(data.files)
                missing = {"u_ilc", "theta_hat", "scenario_yaml", "meta"} - names
                if missing:
                    raise BufferFileError(f"'{path}' lacks {sorted(missing)}: not a learning-"
                                          "buffer file")
                meta = json.loads(bytes(data["meta"]).decode())
                u = data["u_ilc"]
                th = data["theta_hat"]
                scenario_yaml = bytes(data["scenario_yaml"]).decode()
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError,
                RuntimeError, KeyError, UnicodeDecodeError, TypeError) as exc:
            if isinstance(exc, BufferFileError):
                raise
            raise BufferFileError(f"'{path}' is not a readable learning-buffer file: {exc}") \
                from None
        if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
            version = meta.get("format_version") if isinstance(meta, dict) else None
            raise BufferFileError(f"'{path}' has format_version {version!r};"
                                  f" this version reads {FORMAT_VERSION}")
        iteration = meta.get("iteration")
        if not isinstance(iteration, int):
            raise BufferFileError(f"'{path}' has iteration {iteration!r} in its metadata: corrupt")
        buffers = cls(u, th, iteration, scenario_yaml)
        if buffers._digest() != meta.get("sha256"):
            raise BufferFileError(f"'{path}' fails its SHA-256 check: the file is corrupt")
        if expected_samples is not None and buffers.samples != expected_samples:
            raise BufferFileError(f"'{path}' holds {buffers.samples} samples per iteration; "
                                  f"the scenario has {expected_samples}")
        if expected_scenario_yaml is not None and scenario_yaml != expected_scenario_yaml:
            raise BufferFileError(f"'{path}' was learned under a different scenario than the "
                                  "one given; refusing to mix them (compare the scenario "
                                  "stored in the file)")
        return buffers
