"""Learning buffers of (5)-(6): file round trip, integrity, atomic save."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pm_ilc_controller import buffers as buffers_module
from pm_ilc_controller.buffers import FORMAT_VERSION, BufferFileError, LearningBuffers

SRC = Path(__file__).resolve().parents[2] / "src"
SCENARIO = "/**:\n  ros__parameters:\n    scenario_name: test\n"


def make(n=1000, batch=(), iteration=5, seed=0, scenario=SCENARIO):
    rng = np.random.default_rng(seed)
    u = rng.normal(scale=10.0, size=batch + (n,))
    th = rng.normal(size=batch + (n, 2))
    # values that are hard to round-trip through text
    u.flat[0] = np.nextafter(1.0, 2.0)
    u.flat[1] = -0.0
    u.flat[2] = 5e-324
    return LearningBuffers(u, th, iteration, scenario)


# -- round trip -------------------------------------------------------------------

@pytest.mark.parametrize("batch", [(), (3,)])
def test_save_load_round_trip_bit_for_bit(tmp_path, batch):
    b = make(batch=batch)
    path = b.save(tmp_path / "sub" / "buffers.npz")
    assert path.is_file()
    loaded = LearningBuffers.load(path, expected_scenario_yaml=SCENARIO, expected_samples=1000)
    assert loaded.equals(b)
    assert loaded.u_ilc.tobytes() == b.u_ilc.tobytes()  # -0.0 and denormals preserved
    assert np.signbit(loaded.u_ilc.flat[1])
    assert loaded.iteration == 5 and loaded.batch_shape == batch
    # only the target remains in the folder: no temporary files
    assert sorted(p.name for p in path.parent.iterdir()) == ["buffers.npz"]


def test_equals_detects_any_difference():
    b = make(n=10)
    assert b.equals(make(n=10))
    u = b.u_ilc.copy()
    u[3] = np.nextafter(u[3], np.inf)
    assert not b.equals(LearningBuffers(u, b.theta_hat, b.iteration, b.scenario_yaml))
    assert not b.equals(LearningBuffers(b.u_ilc, b.theta_hat, 6, b.scenario_yaml))
    assert not b.equals(b.with_scenario(SCENARIO + "# changed\n"))


def test_overwrite_replaces_previous(tmp_path):
    path = tmp_path / "b.npz"
    make(iteration=1).save(path)
    second = make(iteration=2, seed=1)
    second.save(path)
    assert LearningBuffers.load(path).equals(second)


# -- integrity --------------------------------------------------------------------

def test_checksum_detects_a_flipped_byte(tmp_path):
    b = make(n=64)
    path = b.save(tmp_path / "b.npz")
    raw = bytearray(path.read_bytes())
    # flip one bit inside the stored value u_ilc[10]
    needle = b.u_ilc[10:11].astype("<f8").tobytes()
    offset = bytes(raw).find(needle)
    assert offset > 0 and bytes(raw).count(needle) == 1
    raw[offset] ^= 0x01
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(raw)
    with pytest.raises(BufferFileError):
        LearningBuffers.load(bad)


def test_sha256_detects_tampering_behind_consistent_zip(tmp_path):
    """Rewrite a valid archive with one changed value and the old meta: the SHA-256 catches it.

    The zip CRCs are fine, the SHA-256 over the content is not.
    """
    b = make(n=32)
    path = b.save(tmp_path / "b.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    u = arrays["u_ilc"].copy()
    u[7] += 1e-12
    arrays["u_ilc"] = u
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    bad = tmp_path / "tampered.npz"
    bad.write_bytes(buf.getvalue())
    with pytest.raises(BufferFileError, match="SHA-256"):
        LearningBuffers.load(bad)
    # the iteration count is covered too
    arrays["u_ilc"] = b.u_ilc
    meta = json.loads(bytes(arrays["meta"]).decode())
    meta["iteration"] = 99
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    bad.write_bytes(buf.getvalue())
    with pytest.raises(BufferFileError, match="SHA-256"):
        LearningBuffers.load(bad)


def test_every_single_byte_flip_is_refused_or_harmless(tmp_path):
    """Flip each byte of a small archive: load refuses or returns exactly the saved buffers.

    Load must either refuse with BufferFileError or return exactly the saved buffers
    (flips in unused zip fields).  Any other exception type escapes a caller that
    handles BufferFileError.
    """
    b = make(n=4, scenario="s")
    raw = b.save(tmp_path / "b.npz").read_bytes()
    target = tmp_path / "f.npz"
    other = []
    for i in range(len(raw)):
        m = bytearray(raw)
        m[i] ^= 0x01
        target.write_bytes(m)
        try:
            loaded = LearningBuffers.load(target)
        except BufferFileError:
            continue
        except Exception as exc:  # noqa: BLE001
            other.append((i, type(exc).__name__))
            continue
        assert loaded.equals(b), f"byte {i}: corrupted buffers loaded silently"
    # Every damaged file is refused as a BufferFileError (no other exception leaks)
    # or loads identical buffers; silent corruption never happens.
    assert not other, f"bytes whose flip raised something else than BufferFileError: {other}"


def test_header_bit_flips_raise_buffer_file_error(tmp_path):
    b = make(n=4, scenario="s")
    raw = b.save(tmp_path / "b.npz").read_bytes()
    target = tmp_path / "f.npz"
    central = raw.find(b"PK\x01\x02")  # first central-directory entry
    assert central > 0
    # +8: general-purpose flags (bit 0: encrypted); +10: compression method
    for offset in (central + 8, central + 10):
        m = bytearray(raw)
        m[offset] ^= 0x01
        target.write_bytes(m)
        with pytest.raises(BufferFileError):
            LearningBuffers.load(target)


def test_wrong_scenario_refused(tmp_path):
    path = make().save(tmp_path / "b.npz")
    with pytest.raises(BufferFileError, match="different scenario"):
        LearningBuffers.load(path, expected_scenario_yaml=SCENARIO.replace("test", "other"))
    with pytest.raises(BufferFileError, match="1000 samples per iteration; the scenario has 500"):
        LearningBuffers.load(path, expected_samples=500)


def test_format_version_refused(tmp_path):
    b = make(n=8)
    path = b.save(tmp_path / "b.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(bytes(arrays["meta"]).decode())
    meta["format_version"] = FORMAT_VERSION + 1
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v.npz", **arrays)
    with pytest.raises(BufferFileError, match="format_version"):
        LearningBuffers.load(tmp_path / "v.npz")


# -- non-buffer files -------------------------------------------------------------

def test_loading_a_text_file_refuses_clearly(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("this is not an archive\n")
    with pytest.raises(BufferFileError, match="not a readable learning-buffer file"):
        LearningBuffers.load(path)


def test_loading_an_empty_file_refuses_clearly(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    with pytest.raises(BufferFileError, match="not a readable learning-buffer file"):
        LearningBuffers.load(path)


def test_loading_another_npz_refuses_naming_missing_arrays(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(BufferFileError, match="lacks .*not a learning-buffer file"):
        LearningBuffers.load(path)


def test_loading_a_truncated_archive_refuses(tmp_path):
    raw = make(n=100).save(tmp_path / "b.npz").read_bytes()
    cut = tmp_path / "cut.npz"
    for n in (10, len(raw) // 2, len(raw) - 5):
        cut.write_bytes(raw[:n])
        with pytest.raises(BufferFileError):
            LearningBuffers.load(cut)


def test_loading_a_npy_file_refuses_clearly(tmp_path):
    path = tmp_path / "array.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(BufferFileError):
        LearningBuffers.load(path)


def test_missing_file(tmp_path):
    with pytest.raises(BufferFileError, match="does not exist"):
        LearningBuffers.load(tmp_path / "none.npz")


def test_constructor_refusals():
    with pytest.raises(BufferFileError, match="shape"):
        LearningBuffers(np.zeros(4), np.zeros((4, 3)))
    with pytest.raises(BufferFileError, match="non-finite"):
        LearningBuffers(np.array([0.0, np.nan]), np.zeros((2, 2)))
    with pytest.raises(BufferFileError, match="iteration"):
        LearningBuffers(np.zeros(2), np.zeros((2, 2)), -1)
    z = LearningBuffers.zeros(7, (2,))
    assert z.u_ilc.shape == (2, 7) and z.theta_hat.shape == (2, 7, 2) and z.iteration == 0
    with pytest.raises(ValueError):
        z.u_ilc[0, 0] = 1.0  # read-only


# -- atomicity -----------------------------------------------------------------------

class Crash(Exception):
    pass


@pytest.mark.parametrize("where", ["replace", "fsync", "write"])
def test_crash_mid_save_keeps_previous_file(tmp_path, monkeypatch, where):
    path = tmp_path / "b.npz"
    old = make(iteration=1)
    old.save(path)
    new = make(iteration=2, seed=9)

    def boom(*args, **kwargs):
        raise Crash(where)
    if where == "replace":
        monkeypatch.setattr(buffers_module.os, "replace", boom)
    elif where == "fsync":
        monkeypatch.setattr(buffers_module.os, "fsync", boom)
    else:
        real_fdopen = os.fdopen

        def fdopen(fd, *a, **k):
            fh = real_fdopen(fd, *a, **k)

            class Half:
                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    fh.close()
                    return False

                def write(self, data):
                    fh.write(bytes(data)[: len(data) // 2])
                    fh.flush()
                    raise Crash("write")

                def __getattr__(self, name):
                    return getattr(fh, name)
            return Half()
        monkeypatch.setattr(buffers_module.os, "fdopen", fdopen)
    with pytest.raises(Crash):
        new.save(path)
    monkeypatch.undo()
    assert LearningBuffers.load(path).equals(old)
    # the partial temporary file was removed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.npz"]


def test_crash_mid_save_without_previous_file_leaves_no_target(tmp_path, monkeypatch):
    path = tmp_path / "fresh.npz"

    def boom(*args, **kwargs):
        raise Crash()
    monkeypatch.setattr(buffers_module.os, "replace", boom)
    with pytest.raises(Crash):
        make().save(path)
    monkeypatch.undo()
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_killed_process_mid_save_keeps_previous_file(tmp_path):
    """A real process dying before the rename leaves the previous, complete file.

    The process dies (os._exit, no cleanup) after writing the temporary file but
    before the rename: the target is the previous, complete file; the partial write
    never becomes the target.
    """
    path = tmp_path / "b.npz"
    old = make(iteration=3)
    old.save(path)
    script = textwrap.dedent(f"""
        import os, sys
        sys.path[:0] = [{str(SRC / 'pm_description')!r}, {str(SRC / 'pm_ilc_controller')!r}]
        import numpy as np
        from pm_ilc_controller import buffers as m
        def die(*a, **k):
            os._exit(17)
        m.os.replace = die
        b = m.LearningBuffers(np.ones(1000), np.ones((1000, 2)), 4, "x")
        b.save({str(path)!r})
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == 17, proc.stderr.decode()
    assert LearningBuffers.load(path).equals(old)
    leftovers = [p for p in tmp_path.iterdir() if p.name != "b.npz"]
    # the killed writer leaves its temporary file, which is hidden and never the target
    assert all(p.name.startswith(".b.npz.") and p.name.endswith(".tmp") for p in leftovers)


def test_killed_process_mid_write_keeps_previous_file(tmp_path):
    """Kill the writer with SIGKILL while it is inside the write of the temporary file."""
    path = tmp_path / "b.npz"
    old = make(iteration=3)
    old.save(path)
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path[:0] = [{str(SRC / 'pm_description')!r}, {str(SRC / 'pm_ilc_controller')!r}]
        import numpy as np
        from pm_ilc_controller import buffers as m
        real_fdopen = os.fdopen
        def fdopen(fd, *a, **k):
            fh = real_fdopen(fd, *a, **k)
            real_write = fh.write
            class F:
                def __enter__(self): return self
                def __exit__(self, *e): fh.close(); return False
                def write(self, data):
                    real_write(bytes(data)[:len(data) // 3]); fh.flush()
                    os.kill(os.getpid(), signal.SIGKILL)
                def __getattr__(self, n): return getattr(fh, n)
            return F()
        m.os.fdopen = fdopen
        m.LearningBuffers(np.ones(1000), np.ones((1000, 2)), 4, "x").save({str(path)!r})
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr.decode()
    assert LearningBuffers.load(path).equals(old)
