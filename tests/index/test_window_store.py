"""The compact index's window store and its segment files: windows a descriptor file holds
(int8 codes times a scale) stored as int8 at half the bytes, with the scores of the float16
store; float16 segments (every segment before int8 ones, and windows int8 cannot hold
exactly) still loaded, scored, mixed with int8 ones, and rewritten as int8 by `compact` and
`ensure_files`."""

from __future__ import annotations

import numpy as np
import pytest

from app.index.window_segments import FLOAT16, INT8, SegmentWriter, open_segment, remove_unlisted_segments
from app.index.window_store import RowScorer, WindowStore
from app.storage.quantize import dequantize_windows, quantize_windows
from tests.index.support import DIM, FOVS

#: The default model's panorama: 144 windows of 320 dims, 48 per FOV.
N_BIG, DIM_BIG = 144, 320
FOV_BIG = np.repeat(np.asarray(FOVS, np.float32), N_BIG // len(FOVS))


def unit(rng, n: int, dim: int) -> np.ndarray:
    x = rng.normal(size=(n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def file_windows(rng, n: int = N_BIG, dim: int = DIM_BIG) -> np.ndarray:
    """Unit windows as a format-2 descriptor file gives them back (codes times a scale)."""
    return dequantize_windows(*quantize_windows(unit(rng, n, dim)))


def flushed_store(directory, panoramas: dict[int, np.ndarray], fov=FOV_BIG) -> WindowStore:
    """A store of ``panoramas`` (pid -> windows) added and flushed to segment files."""
    store = WindowStore(directory, next(iter(panoramas.values())).shape[1])
    for p, xp in panoramas.items():
        store.add(p, xp, fov)
    store.flush()
    return store


def legacy_store(directory, panoramas: dict[int, np.ndarray], fov=FOV_BIG) -> WindowStore:
    """A store restored from a float16 segment and a manifest entry as written before int8
    segments (no ``encoding``)."""
    dim = next(iter(panoramas.values())).shape[1]
    writer = SegmentWriter(directory, dim, FLOAT16)
    starts = [writer.write(x.astype(np.float16), fov) for x in panoramas.values()]
    segment = writer.close()
    described = {"dim": dim, "segments": [{"name": segment.name, "rows": segment.rows}]}
    arrays = {"panorama_id": np.array(list(panoramas)), "segment": np.zeros(len(starts), int),
              "start": np.array(starts), "count": np.full(len(starts), len(fov))}
    store = WindowStore.restore(directory, described, arrays)
    assert store.segments[0].encoding == FLOAT16
    return store


def best(x: dict[int, np.ndarray], pids, q, fov_key=None):
    """Float32 brute force: each panorama's best score and the row that gives it."""
    scores, rows = [], []
    for p in pids:
        keep = np.arange(len(FOV_BIG)) if fov_key is None else np.flatnonzero(FOV_BIG == fov_key)
        s = x[p][keep] @ q
        scores.append(s.max())
        rows.append(int(keep[np.argmax(s)]))
    return np.array(scores, np.float32), rows


def test_file_windows_are_stored_as_int8_at_half_the_bytes(tmp_path):
    rng = np.random.default_rng(0)
    x = {p: file_windows(rng) for p in range(5)}
    store = flushed_store(tmp_path, x)
    (segment,) = store.segments
    assert segment.encoding == INT8 and segment.vectors.dtype == np.int8
    sizes = {path.suffix: path.stat().st_size for path in tmp_path.glob(f"{segment.name}.*")}
    assert sizes == {".i8": 5 * N_BIG * DIM_BIG, ".scale": 5 * N_BIG * 4, ".fov": 5 * N_BIG * 4}
    assert sum(sizes.values()) / 5 == 47_232  # per panorama; 92,736 in float16
    for p in range(5):
        np.testing.assert_array_equal(store.windows(p)[0], x[p])  # exactly the file's values
    q = unit(rng, 1, DIM_BIG)[0]
    for fov_key in (None, 90.0):
        scores, rows = store.best_windows(list(range(5)), q, fov_key)
        expected, expected_rows = best(x, range(5), q, fov_key)
        np.testing.assert_allclose(scores, expected, rtol=0, atol=1e-6)
        assert rows.tolist() == expected_rows
    assert store.describe()["segments"][0]["encoding"] == "int8"
    restored = WindowStore.restore(tmp_path, store.describe(), store.location_arrays())
    assert restored.segments[0].encoding == INT8
    np.testing.assert_array_equal(restored.best_windows([4, 0, 2], q)[0],
                                  store.best_windows([4, 0, 2], q)[0])


def test_a_known_fov_scores_only_its_windows_in_int8_even_when_they_are_not_contiguous(tmp_path):
    rng = np.random.default_rng(6)
    fov = np.tile(np.asarray(FOVS, np.float32), 4)  # 60, 90, 120, 60, ...: rows picked one by one
    x = {p: file_windows(rng, 12, DIM) for p in range(3)}
    store = flushed_store(tmp_path, x, fov)
    assert store.segments[0].encoding == INT8
    q = unit(rng, 1, DIM)[0]
    scores, rows = store.best_windows([2, 0, 1], q, 90.0)
    for p, score, row in zip([2, 0, 1], scores, rows):
        keep = np.flatnonzero(fov == 90.0)
        assert abs(score - (x[p][keep] @ q).max()) < 1e-6 and row == keep[np.argmax(x[p][keep] @ q)]


def test_int8_scores_equal_the_float16_store_of_the_same_windows(tmp_path):
    rng = np.random.default_rng(1)
    x = {p: file_windows(rng) for p in range(20)}
    int8 = flushed_store(tmp_path / "int8", x)
    assert [s.encoding for s in int8.segments] == [INT8]
    (tmp_path / "f16").mkdir()
    float16 = legacy_store(tmp_path / "f16", x)
    pids = rng.permutation(20).tolist()[:15]
    for q in unit(rng, 5, DIM_BIG):
        for fov_key in (None, 60.0, 120.0):
            got, got_rows = int8.best_windows(pids, q, fov_key)
            legacy, legacy_rows = float16.best_windows(pids, q, fov_key)
            np.testing.assert_allclose(got, legacy, rtol=0, atol=1e-6)
            assert got_rows.tolist() == legacy_rows.tolist()


def test_a_store_mixes_float16_and_int8_segments_and_compacts_float16_into_int8(tmp_path):
    rng = np.random.default_rng(2)
    x = {p: file_windows(rng) for p in range(10)}
    x[10] = unit(rng, N_BIG, DIM_BIG)  # e.g. whitened: int8 cannot hold it exactly
    store = legacy_store(tmp_path, {p: x[p] for p in range(6)})
    for p in range(6, 11):
        store.add(p, x[p], FOV_BIG)
    store.flush()  # one flush, two segments: the file windows in int8, the other in float16
    assert [s.encoding for s in store.segments] == [FLOAT16, INT8, FLOAT16]
    assert [store.locations[p][0] for p in (0, 6, 10)] == [0, 1, 2]
    q = unit(rng, 1, DIM_BIG)[0]
    expected, expected_rows = best(x, range(10), q)
    scores, rows = store.best_windows(list(range(11)), q)
    np.testing.assert_allclose(scores[:10], expected, rtol=0, atol=1e-6)
    assert rows[:10].tolist() == expected_rows
    x16 = x[10].astype(np.float16).astype(np.float32)  # as float16 holds it
    assert abs(scores[10] - (x16 @ q).max()) < 1e-6
    described = store.describe()
    assert [s.get("encoding") for s in described["segments"]] == ["float16", "int8", "float16"]
    restored = WindowStore.restore(tmp_path, described, store.location_arrays())
    np.testing.assert_array_equal(restored.best_windows(list(range(11)), q)[0], scores)

    for p in range(4):
        store.remove(p)  # 4 of the float16 segment's 6 panoramas dead
    assert store.compact() == 1
    assert [s.encoding for s in store.segments] == [INT8, FLOAT16, INT8]
    assert store.locations[4][0] == store.locations[5][0] == 2
    assert store.live_rows == store.total_rows == 7 * N_BIG
    after, after_rows = store.best_windows(list(range(4, 11)), q)
    np.testing.assert_allclose(after, scores[4:], rtol=0, atol=1e-6)
    assert after_rows.tolist() == rows[4:].tolist()
    for p in (4, 5):
        np.testing.assert_array_equal(store.windows(p)[0], x[p])
    restored = WindowStore.restore(tmp_path, store.describe(), store.location_arrays())
    np.testing.assert_array_equal(restored.best_windows(list(range(4, 11)), q)[0], after)


def test_ensure_files_rewrites_a_removed_float16_segment_as_int8(tmp_path):
    rng = np.random.default_rng(3)
    x = {p: file_windows(rng) for p in range(4)}
    store = legacy_store(tmp_path, x)
    q = unit(rng, 1, DIM_BIG)[0]
    before = store.best_windows([0, 1, 2, 3], q)
    store.ensure_files()  # all there: nothing rewritten
    old = store.segments[0].name
    assert store.segments[0].encoding == FLOAT16
    (tmp_path / f"{old}.f16").unlink()  # another process swept it
    store.ensure_files()
    (segment,) = store.segments
    assert segment.name != old and segment.encoding == INT8
    assert all((tmp_path / f"{segment.name}{s}").is_file() for s in (".i8", ".scale", ".fov"))
    after = store.best_windows([0, 1, 2, 3], q)
    np.testing.assert_allclose(after[0], before[0], rtol=0, atol=1e-6)
    assert after[1].tolist() == before[1].tolist()
    restored = WindowStore.restore(tmp_path, store.describe(), store.location_arrays())
    np.testing.assert_array_equal(restored.best_windows([0, 1, 2, 3], q)[0], after[0])


def test_windows_int8_cannot_hold_exactly_stay_float16_through_flush_compact_and_restore(tmp_path):
    rng = np.random.default_rng(1)
    store = WindowStore(tmp_path, DIM, max_pending_bytes=1 << 30)
    fov = np.repeat(np.asarray(FOVS), 4).astype(np.float32)
    x = {p: rng.normal(size=(12, DIM)).astype(np.float32) for p in range(10)}
    for p in range(6):
        store.add(p, x[p], fov)
    store.flush()
    for p in range(6, 10):
        store.add(p, x[p], fov)  # pending, in RAM
    q = rng.normal(size=DIM).astype(np.float32)
    expected = np.array([(x[p] @ q).max() for p in range(10)])
    scores, windows = store.best_windows(list(range(10)), q)
    np.testing.assert_allclose(scores, expected, atol=1e-2)
    assert windows.tolist() == [int(np.argmax(x[p].astype(np.float16).astype(np.float32) @ q)) for p in range(10)]
    only_90 = np.array([(x[p][4:8] @ q).max() for p in range(10)])
    scores, windows = store.best_windows(list(range(10)), q, 90.0)
    np.testing.assert_allclose(scores, only_90, atol=1e-2)
    assert set(windows.tolist()) <= {4, 5, 6, 7}
    scores, windows = store.best_windows([0], q, 75.0)
    assert np.isneginf(scores).all() and windows.tolist() == [-1]  # no window of that FOV
    for p in range(4):
        store.remove(p)  # 4 of the first segment's 6 panoramas dead
    store.flush()
    assert len(store.segments) == 2 and store.compact() == 1 and len(store.segments) == 2
    assert store.live_rows == store.total_rows == 6 * 12
    assert {s.encoding for s in store.segments} == {FLOAT16} and not list(tmp_path.glob("*.i8"))
    restored = WindowStore.restore(tmp_path, store.describe(), store.location_arrays())
    np.testing.assert_array_equal(restored.best_windows(list(range(4, 10)), q)[0],
                                  store.best_windows(list(range(4, 10)), q)[0])
    with pytest.raises(ValueError):
        bad = store.describe()
        bad["segments"][0]["rows"] += 1
        WindowStore.restore(tmp_path, bad, store.location_arrays())


def test_open_segment_refuses_files_that_do_not_match(tmp_path):
    rng = np.random.default_rng(4)
    writer = SegmentWriter(tmp_path, DIM, INT8)
    codes, scale = quantize_windows(unit(rng, 12, DIM))
    writer.write(codes, np.full(12, 90.0), scale)
    segment = writer.close()
    assert open_segment(tmp_path, segment.name, 12, DIM, INT8).encoding == INT8
    with pytest.raises(ValueError, match="unknown window segment encoding 'int4'"):
        open_segment(tmp_path, segment.name, 12, DIM, "int4")
    with pytest.raises(FileNotFoundError):  # read as float16: no .f16 file
        open_segment(tmp_path, segment.name, 12, DIM, FLOAT16)
    scale_path = tmp_path / f"{segment.name}.scale"
    scale_path.write_bytes(scale_path.read_bytes()[:-4])
    with pytest.raises(ValueError, match="file sizes differ"):
        open_segment(tmp_path, segment.name, 12, DIM, INT8)


def test_unlisted_segment_files_of_both_encodings_are_removed(tmp_path):
    rng = np.random.default_rng(5)
    store = WindowStore(tmp_path, DIM)
    store.add(0, file_windows(rng, 12, DIM), np.full(12, 90.0))
    store.add(1, unit(rng, 12, DIM), np.full(12, 90.0))
    store.flush()
    kept, dropped = store.segments
    (tmp_path / "other.bin").write_bytes(b"x")
    remove_unlisted_segments(tmp_path, {kept.name}, set(), older_than_s=-1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"{kept.name}.i8", f"{kept.name}.scale", f"{kept.name}.fov", "other.bin"])
    assert dropped.encoding == FLOAT16


@pytest.mark.parametrize("buffer_rows", [1, 3, 7, 1000])
def test_row_scorer_gives_the_float32_products_across_buffer_boundaries(buffer_rows):
    rng = np.random.default_rng(2)
    parts, values = [], []
    for i, n in enumerate((0, 5, 1, 9, 0, 4, 6)):
        if i % 2:
            codes, scale = quantize_windows(rng.normal(size=(n, DIM)))
            parts.append((codes, scale))
            values.append(dequantize_windows(codes, scale))
        else:
            x = rng.normal(size=(n, DIM)).astype(np.float16)
            parts.append((x, None))
            values.append(x.astype(np.float32))
    q = rng.normal(size=DIM).astype(np.float32)
    scores = RowScorer(DIM, buffer_bytes=buffer_rows * 4 * DIM).scores(parts, q)
    expected = np.concatenate([x @ q for x in values])
    assert scores.dtype == np.float32 and scores.shape == expected.shape
    np.testing.assert_allclose(scores, expected, rtol=1e-6, atol=1e-6)
    assert RowScorer(DIM).scores([], q).shape == (0,)


def test_best_windows_advises_every_candidates_rows_of_the_memory_map_first(tmp_path, monkeypatch):
    """A store larger than the page cache is read at the disk's parallelism, not fault by
    fault: the candidates' rows and scales (page-aligned ranges of the mapped files) are
    advised before any is scored."""
    import mmap

    from app.index import window_segments

    rng = np.random.default_rng(2)
    x = {p: file_windows(rng) for p in range(6)}
    store = flushed_store(tmp_path, x)
    seg = store.segments[0]
    advised: list[tuple[int, int]] = []

    def madvise(addr, length, advice):
        assert advice == mmap.MADV_WILLNEED and addr % mmap.PAGESIZE == 0
        advised.append((addr, addr + length))
        return 0

    monkeypatch.setattr(window_segments, "_MADVISE", madvise)
    q = unit(rng, 1, DIM_BIG)[0]
    for fov_key, rows in ((None, slice(0, N_BIG)), (90.0, slice(48, 96))):
        advised.clear()
        scores, _ = store.best_windows([4, 1], q, fov_key)
        np.testing.assert_allclose(scores, best(x, [4, 1], q, fov_key)[0], rtol=0, atol=1e-6)
        for p in (4, 1):  # each candidate's codes and scales inside an advised range
            for arr in (seg.vectors, seg.scale):
                part = arr[p * N_BIG:(p + 1) * N_BIG][rows]
                lo, hi = part.ctypes.data, part.ctypes.data + part.nbytes
                assert any(a <= lo and hi <= b for a, b in advised), (p, fov_key)
        assert len(advised) == 4
    monkeypatch.undo()
    assert window_segments.prefetch([seg.vectors[:10], None, seg.vectors[::2]]) == 1  # real call
