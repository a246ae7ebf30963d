"""Where the controller keeps its learning buffers between runs (pure, no rclpy).

Each finished iteration is saved twice in ``buffers.directory``:
``iteration_NNNN.npz`` and ``latest.npz`` (what ``buffers.resume`` loads).  The
saves run on a worker thread, so that the 1 kHz loop never waits for a disk.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

from pm_description.scenario import ScenarioError
from pm_ros_common.log import Log

from .buffers import BufferFileError, LearningBuffers

__all__ = ["LATEST_BUFFERS", "BackgroundSaver", "load_latest", "resume_buffers"]

LATEST_BUFFERS = "latest.npz"


def load_latest(folder: Path, scenario_yaml: str) -> LearningBuffers | None:
    """Return ``folder/latest.npz`` checked against the trial's scenario, None if absent.

    Raises ScenarioError when the file exists but cannot be resumed from (another
    scenario, a damaged file).
    """
    path = folder / LATEST_BUFFERS
    if not path.is_file():
        return None
    try:
        return LearningBuffers.load(path, expected_scenario_yaml=scenario_yaml)
    except BufferFileError as exc:
        raise ScenarioError(f"buffers.resume: {exc}") from None


def resume_buffers(folder: Path | None, scenario_yaml: str, log: Log
                   ) -> tuple[LearningBuffers | None, str]:
    """Return the buffers ``buffers.resume`` starts from and their SHA-256 (None, '' if none).

    Raises ScenarioError without a folder, or for a file that cannot be resumed from.
    """
    if folder is None:
        raise ScenarioError("buffers.resume = true needs buffers.directory")
    buffers = load_latest(folder, scenario_yaml)
    path = folder / LATEST_BUFFERS
    if buffers is None:    # said as a warning: a mistyped folder must not pass unseen
        log.warning(f"buffers.resume: no {path} (yet), starting from zero")
        return None, ""
    sha256 = buffers.sha256()
    log.info(f"resuming from {path}: {buffers.iteration} iterations learned, sha256 {sha256}")
    return buffers, sha256


class BackgroundSaver:
    """Save each finished iteration's buffers into ``folder`` from one worker thread.

    A save that fails is reported to ``on_error`` as it fails (from the worker
    thread) and kept: :meth:`close` returns every failure of the trial.
    """

    def __init__(self, folder: Path,
                 on_error: Callable[[LearningBuffers, BaseException], None] | None = None
                 ) -> None:
        self.folder = folder
        self._on_error = on_error
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="buffer_saver")
        self._saves: list[Future[Any]] = []
        self.errors: list[BaseException] = []

    def __call__(self, buffers: LearningBuffers) -> None:
        """Queue the save of ``buffers`` (iteration_NNNN.npz, then latest.npz)."""
        self._saves = [f for f in self._saves if not f.done()]
        self._saves.append(self._pool.submit(self._save, buffers))

    def _save(self, buffers: LearningBuffers) -> None:
        try:
            buffers.save(self.folder / f"iteration_{buffers.iteration:04d}.npz")
            buffers.save(self.folder / LATEST_BUFFERS)
        except Exception as exc:  # noqa: BLE001 - any failure is the caller's to report
            self.errors.append(exc)
            if self._on_error is not None:
                self._on_error(buffers, exc)

    def close(self) -> list[BaseException]:
        """Wait for the pending saves; return the errors of every save that failed."""
        self._pool.shutdown(wait=True)
        return list(self.errors)
