"""The controller's buffer store: saves off the 1 kHz thread, and no failure goes unreported."""

from __future__ import annotations

import numpy as np

from pm_ilc_controller.buffers import LearningBuffers
from pm_ilc_controller.persistence import LATEST_BUFFERS, BackgroundSaver, load_latest


def buffers(iteration: int) -> LearningBuffers:
    return LearningBuffers(np.full(10, float(iteration)), np.zeros((10, 2)), iteration, "s: 1\n")


def test_each_finished_iteration_is_saved_twice_and_latest_is_the_last(tmp_path):
    saver = BackgroundSaver(tmp_path)
    for i in (1, 2, 3):
        saver(buffers(i))
    assert saver.close() == []
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "iteration_0001.npz", "iteration_0002.npz", "iteration_0003.npz", LATEST_BUFFERS]
    assert load_latest(tmp_path, "s: 1\n").equals(buffers(3))


def test_a_failed_save_is_reported_at_once_and_still_returned_at_close(tmp_path):
    """A save that failed long before close() (its future already done) is not dropped."""
    target = tmp_path / "not_a_folder"
    target.write_text("a file where the buffers folder should be\n")
    reported: list[tuple[int, BaseException]] = []
    saver = BackgroundSaver(target, lambda b, exc: reported.append((b.iteration, exc)))
    saver(buffers(1))
    saver._pool.submit(lambda: None).result()   # the first save has run (one worker, in order)
    saver(buffers(2))                            # drops the finished future from its list
    errors = saver.close()
    assert [i for i, _ in reported] == [1, 2]
    assert len(errors) == 2 and all(isinstance(e, OSError) for e in errors)
