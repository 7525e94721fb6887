"""The .npy readers fuzzed with malformed files (hypothesis): a float array or a named error, never
any other exception, never a hang, never pickle.

Each example starts from np.save output of a small random array (any dtype, 0-3 dims, NaN/Inf,
big-endian, Fortran order, object arrays saved with allow_pickle=True) and mutates it: a rewritten
header (generated dict text, random text, absurd shapes, a wrong length field, another version),
then truncated, overwritten or extended bytes. Deterministic (derandomize) and without a database.
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from guards import time_limit
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_datamodule import D, write_motion_dir

from datamodules import MotionDataError, MotionDataModule, MotionDataWarning
from datamodules.dataset import MemmapFeatures
from datamodules.npy import BadMotionFile, check_motion_file, read_motion, read_npy_header, read_stats_file

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,  # no timing in the suite (a loaded 2-core machine is slow); a hang is cut by time_limit
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
NAME = "fuzzed.npy"
FLOATS = ["<f2", "<f4", ">f4", "<f8", ">f8"]
OTHERS = ["<i4", "|u1", "|b1", "<c8", ">c16", "<U3", "|S3", "<M8[s]", "<m8[ms]", [("a", "<f4"), ("b", "<i2")]]


class PickleInvoked(BaseException):
    """Raised by the guarded pickle.load: a BaseException, so that no `except Exception` hides it."""


@pytest.fixture(autouse=True)
def no_pickle(monkeypatch):
    """Any unpickling during these tests fails the test (numpy unpickles through pickle.load)."""

    def refuse(*args, **kwargs):
        raise PickleInvoked("pickle was invoked while reading a .npy file")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)


# ---------------------------------------------------------------------- strategies


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=array.dtype.hasobject)
    return buffer.getvalue()


def header_span(data: bytes) -> tuple[int, int]:
    """(size of the header-length field, offset of the data) of np.save output."""
    field = 2 if data[6] == 1 else 4
    return field, 8 + field + int.from_bytes(data[8 : 8 + field], "little")


def with_header(data: bytes, text: bytes, length: int | None = None) -> bytes:
    """`data` with its header text replaced by `text` (padded as np.save does), length field `length`."""
    field, offset = header_span(data)
    text = text + b" " * (-(8 + field + len(text) + 1) % 64) + b"\n"
    length = len(text) if length is None else length
    return data[:8] + length.to_bytes(field, "little") + text + data[offset:]


def float_elements(dtype: str, low: float | None = None) -> st.SearchStrategy[float]:
    bound = min(1e6, float(np.finfo(dtype).max))
    return st.floats(-bound if low is None else low, bound, width=8 * np.dtype(dtype).itemsize)


@st.composite
def arrays(draw, shapes: st.SearchStrategy[tuple[int, ...]], low: float | None = None) -> np.ndarray:
    """A small array of any dtype, with NaN/Inf (or a float64 beyond float32) injected at times;
    its float values >= `low` when given (e.g. a valid Std.npy is positive)."""
    kind = draw(st.sampled_from(["float"] * 4 + ["other", "object"]))
    if kind == "object":
        items = draw(st.lists(st.one_of(st.integers(), st.text(max_size=3), st.just({"a": 1})), max_size=4))
        array = np.empty(len(items), dtype=object)
        array[:] = items
        return array
    dtype = draw(st.sampled_from(FLOATS if kind == "float" else OTHERS))
    elements = float_elements(dtype, low) if kind == "float" else None
    array = draw(hnp.arrays(np.dtype(dtype), draw(shapes), elements=elements))
    if kind == "float" and array.size and draw(st.booleans()):
        bad = [np.nan, np.inf, -np.inf] + ([1e39] if np.dtype(dtype).itemsize == 8 else [])
        array.flat[draw(st.integers(0, array.size - 1))] = draw(st.sampled_from(bad))
    if array.ndim == 2 and draw(st.booleans()):
        array = np.asfortranarray(array)
    return array


ANY_SHAPES = st.one_of(
    st.tuples(st.integers(0, 6), st.integers(0, 6)),
    hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
)
MOTION_SHAPES = st.tuples(st.integers(0, 60), st.sampled_from([D, D, D, 5]))

DESCRS = ["'<f4'", "'>f8'", "'<f2'", "'|O'", "'<c16'", "'<U3'", "'|b1'", "'<M8[s]'", "'V8'", "'|S0'",
          "[('a', '<f4')]", "[('a', '<f4'), ('b', '|O')]", "('<f4', (2,))", "'<f4x'", "7", "None", "'f'"]  # fmt: skip
ORDERS = ["False", "True", "0", "None", "'x'"]
WEIRD_SHAPES = ["(True, 3)", "(3.5, 2)", "'abc'", "[3, 4]", "()", "(-1, 23)", "(10**3, 2)", "(3L, 4L)"]


def shape_text(dims: tuple[int, ...]) -> str:
    return f"({', '.join(map(str, dims))}{',' if len(dims) == 1 else ''})"


@st.composite
def header_dicts(draw, data: bytes) -> bytes:
    """Header dict text: real or wrong values for each key, at times a key missing or one more."""
    original = data[header_span(data)[0] + 8 : header_span(data)[1]].decode("latin1")
    real_descr = original.split("'descr': ")[1].split(", 'fortran_order'")[0]
    big = st.integers(-3, 10**30)
    values = {
        "descr": draw(st.one_of(st.just(real_descr), st.sampled_from(DESCRS))),
        "fortran_order": draw(st.sampled_from(ORDERS)),
        "shape": draw(
            st.one_of(
                st.lists(st.integers(0, 100), max_size=3).map(lambda d: shape_text(tuple(d))),
                st.lists(big, min_size=1, max_size=20).map(lambda d: shape_text(tuple(d))),
                st.sampled_from(WEIRD_SHAPES),
            )
        ),
    }
    keys = draw(st.sampled_from(["all", "one missing", "one more"]))
    if keys == "one missing":
        del values[draw(st.sampled_from(sorted(values)))]
    elif keys == "one more":
        values["extra"] = "1"
    return ("{" + "".join(f"'{k}': {v}, " for k, v in values.items()) + "}").encode("latin1")


@st.composite
def malformed_npy(
    draw, shapes: st.SearchStrategy[tuple[int, ...]] = ANY_SHAPES, low: float | None = None
) -> bytes:
    """np.save output of a random array (floats >= `low` when given), its header and then its
    bytes mutated (or not)."""
    data = npy_bytes(draw(arrays(shapes, low)))
    field, offset = header_span(data)
    header = draw(st.sampled_from(["keep"] * 3 + ["dict", "text", "absurd", "length", "version"]))
    if header == "dict":
        data = with_header(data, draw(header_dicts(data)))
    elif header == "text":
        data = with_header(data, draw(st.text(max_size=120)).encode("utf-8"))
    elif header == "absurd":  # a huge claimed shape (10**12 frames, or an overflowing product), little data
        dims = draw(st.sampled_from([(10**12, 263), (2**62, 2**62), (2**31, 2**31, 2**31), (10**18,) * 4]))
        text = (
            data[8 + field : offset].decode("latin1").split("'shape': ")[0]
            + f"'shape': {shape_text(dims)}, }}"
        )
        data = with_header(data, text.encode("latin1"))
    elif header == "length":
        data = with_header(
            data, data[8 + field : offset].rstrip(), draw(st.integers(0, 2 ** (8 * field) - 1))
        )
    elif header == "version":
        data = (
            data[:6]
            + bytes([draw(st.sampled_from([0, 1, 2, 3, 4, 255])), draw(st.integers(0, 255))])
            + data[8:]
        )
    if data[6] in (1, 2, 3):
        offset = header_span(data)[1]
    tail = draw(st.sampled_from(["keep"] * 3 + ["truncate", "overwrite", "append"]))
    if tail == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif tail == "overwrite":
        at = draw(st.integers(0, min(len(data), offset + 8) - 1))
        data = data[:at] + draw(st.binary(min_size=1, max_size=4)) + data[at + 4 :]
    elif tail == "append":
        data = data + draw(st.binary(min_size=1, max_size=16))
    return data


# ---------------------------------------------------------------------- checks


def checked(path: Path, read) -> np.ndarray | None:
    """read(path): a float array, or None for a MotionDataError naming the file on one line."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a reader's warning is no way to report a bad file
            return read(path)
    except MotionDataError as e:
        assert path.name in str(e) and "\n" not in str(e), str(e)
        return None


def check_motion_readers(path: Path) -> np.ndarray | None:
    """Every motion reader agrees: the same checked (T, D) float array, or a named error."""
    results = [checked(path, lambda p, m=m: read_motion(p, mmap=m)) for m in (False, True)]
    problem = check_motion_file(path)
    if results[0] is None:
        assert results[1] is None and isinstance(problem, str) and problem and "\n" not in problem
        return None
    x = results[0]
    assert problem is None and x.dtype.kind == "f" and x.ndim == 2 and min(x.shape) >= 1
    assert np.isfinite(x.astype(np.float32)).all()
    np.testing.assert_array_equal(results[1], x)
    np.testing.assert_array_equal(np.load(path, allow_pickle=False), x)  # what np.load reads, too
    assert read_npy_header(path) == (x.shape, x.dtype)
    features = MemmapFeatures([path])
    np.testing.assert_array_equal(features._raw(0), x.astype(np.float32))
    return x


@settings(FUZZ, max_examples=400)
@given(data=malformed_npy())
def test_motion_readers_give_a_float_array_or_an_error_naming_the_file(tmp_path, data):
    path = tmp_path / NAME
    path.write_bytes(data)
    with time_limit():
        check_motion_readers(path)


@settings(FUZZ, max_examples=150)
@given(data=malformed_npy(st.one_of(st.tuples(st.integers(0, 40)), ANY_SHAPES)))
def test_stats_reader_gives_a_float32_vector_or_an_error_naming_the_file(tmp_path, data):
    path = tmp_path / NAME
    path.write_bytes(data)
    with time_limit():
        stats = checked(path, lambda p: read_stats_file(p, None))
    if stats is not None:
        assert stats.dtype == np.float32 and stats.ndim == 1 and len(stats) >= 1 and np.isfinite(stats).all()


@pytest.fixture(scope="module")
def fuzz_root(tmp_path_factory) -> Path:
    """Three good train motions, two val, one test (D features); train.txt also lists `fuzzed`."""
    root = tmp_path_factory.mktemp("fuzz_data")
    write_motion_dir(root, {"train": [40, 48, 56], "val": [40, 44], "test": [40]})
    with (root / "train.txt").open("a") as f:
        f.write("fuzzed\n")
    return root


@settings(FUZZ, max_examples=40)
@given(data=malformed_npy(MOTION_SHAPES))
def test_setup_names_a_fuzzed_file_or_skips_it_and_keeps_the_good_ones(fuzz_root, data):
    path = fuzz_root / "new_joint_vecs" / NAME
    path.write_bytes(data)
    problem = check_motion_file(path, D)
    good = ["train_000", "train_001", "train_002"] + (["fuzzed"] if problem is None else [])
    kwargs = {"feature_dim": D, "min_length": 1, "drop_longer_than": None, "batch_size": 2}
    with time_limit(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # normalising a valid fuzzed file may overflow
        for policy, mmap in (("error", False), ("error", True), ("skip", False), ("skip", True)):
            for stats in ("Mean.npy", "Std.npy"):
                (fuzz_root / stats).unlink(missing_ok=True)  # recomputed from the train split each time
            dm = MotionDataModule(data_dir=fuzz_root, on_bad_file=policy, mmap=mmap, **kwargs)
            if problem is not None and policy == "error":
                with pytest.raises(MotionDataError) as err:
                    dm.setup("fit")
                assert f"new_joint_vecs/{NAME}: {problem}" in str(err.value)
                continue
            with pytest.warns(MotionDataWarning, match=rf"{NAME}: ") if problem else contextlib.nullcontext():
                dm.setup("fit")
            assert sorted(dm.dataset("train").names) == sorted(good)


@settings(FUZZ, max_examples=40)  # about one in ten is a valid Std.npy
@given(data=malformed_npy(st.tuples(st.sampled_from([D, D, 5])), low=0.5))
def test_setup_names_a_fuzzed_std_file(fuzz_root, data):
    motion = np.random.default_rng(0).normal(size=(50, D)).astype(np.float32)
    (fuzz_root / "new_joint_vecs" / NAME).write_bytes(npy_bytes(motion))
    mean = np.linspace(-1.0, 1.0, D, dtype=np.float32)
    np.save(fuzz_root / "Mean.npy", mean)
    (fuzz_root / "Std.npy").write_bytes(data)
    try:
        with time_limit():
            try:
                dm = MotionDataModule(data_dir=fuzz_root, feature_dim=D, min_length=1, mode="motion")
                dm.setup("fit")
            except MotionDataError as e:
                assert str(e).startswith(f"{fuzz_root / 'Std.npy'} ") and "\n" not in str(e), str(e)
                return
        # accepted: a (D,) float file of finite positive entries, used as written, on every motion
        written = np.load(fuzz_root / "Std.npy", allow_pickle=False)
        assert written.shape == (D,) and written.dtype.kind == "f"
        std = written.astype(np.float32)
        assert np.isfinite(std).all() and (std > 0).all()
        np.testing.assert_array_equal(dm.std.numpy(), std)
        np.testing.assert_array_equal(dm.mean.numpy(), mean)
        train = dm.dataset("train")
        item = train[list(train.names).index(NAME.removesuffix(".npy"))]  # whole: 50 frames < max_length
        assert item["length"] == 50
        np.testing.assert_allclose(item["motion"].numpy(), (motion - mean) / std, rtol=1e-5, atol=1e-6)
    finally:
        (fuzz_root / "Mean.npy").unlink()
        (fuzz_root / "Std.npy").unlink()


# ---------------------------------------------------------------------- each case by name


VALID = npy_bytes(np.arange(12, dtype=np.float32).reshape(3, 4))
OBJECTS = npy_bytes(np.array([{"a": 1}, None], dtype=object))


def header(shape: str, descr: str = "<f4") -> bytes:
    """VALID (3 x 4 float32) with a header claiming `shape` (text) and `descr`."""
    return with_header(VALID, f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}".encode())


HUGE = 2**64
CASES = {  # name -> (file bytes, what the reason says)
    "empty": (b"", "is empty"),
    "bad magic": (b"PK\x03\x04 a zip file", "expected the magic string"),
    "truncated magic": (VALID[:4], "inside the magic string"),
    "truncated version": (VALID[:7], "inside the format version"),
    "truncated length": (VALID[:9], "inside the header length"),
    "truncated header": (VALID[:40], "inside its 118-byte header"),
    "header not a dict": (with_header(VALID, b"[1, 2, 3]"), "header is not a dict of descr, fortran_order"),
    "header not a literal": (with_header(VALID, b"{'descr': __import__('os')}"), "malformed node or string"),
    "header too long": (VALID[:8] + (60000).to_bytes(2, "little") + b"{" * 60000, "expected at most 10000"),
    "version 9.0": (VALID[:6] + b"\x09\x00" + VALID[8:], "format version 9.0, expected 1.0, 2.0 or 3.0"),
    "negative shape": (header("(-3, 4)"), "expected non-negative integers"),
    "object array": (OBJECTS, "needs pickle"),
    "structured": (npy_bytes(np.zeros((3, 4), [("a", "<f4")])), "(records or raw bytes), expected a float"),
    "strings": (npy_bytes(np.full((3, 4), "x")), "has dtype <U1 (strings), expected a float array"),
    "bytes": (npy_bytes(np.full((3, 4), b"x")), "has dtype |S1 (bytes)"),
    "bool": (npy_bytes(np.ones((3, 4), bool)), "has dtype bool (booleans)"),
    "int": (npy_bytes(np.ones((3, 4), np.int64)), "has dtype int64 (integers)"),
    "complex": (
        npy_bytes(np.ones((3, 4), complex)),
        "has dtype complex128 (complex numbers), expected a float",
    ),
    "datetime": (npy_bytes(np.zeros((3, 4), "M8[s]")), "has dtype datetime64[s] (datetimes)"),
    "0-d": (npy_bytes(np.float32(1)), "has shape (), expected (T, D)"),
    "1-d": (npy_bytes(np.ones(4, np.float32)), "has shape (4,), expected (T, D)"),
    "3-d": (npy_bytes(np.ones((2, 3, 4), np.float32)), "has shape (2, 3, 4), expected (T, D)"),
    "zero frames": (npy_bytes(np.ones((0, 4), np.float32)), "has 0 frames"),
    "zero dims": (npy_bytes(np.ones((3, 0), np.float32)), "0 features per frame"),
    "absurd shape": (
        header("(1000000000000, 263)"),
        "claims shape (1000000000000, 263) of float32 (1052000000000000",
    ),
    "overflowing product": (
        header(f"({HUGE}, {HUGE}, {HUGE})", "<f8"),
        "(~2^64, ~2^64, ~2^64) of float64 (~2^195",
    ),
    "truncated payload": (VALID[:-5], "but only 43 bytes follow the 128-byte header"),
    "trailing bytes": (VALID + b"\0" * 8, "8 bytes follow the 48 bytes of data its header claims"),
    "nan": (
        npy_bytes(np.array([[0.0, np.nan]], np.float32)),
        "NaN or Inf (1 values as float32, first at frame 0, dim 1)",
    ),
    "inf": (npy_bytes(np.array([[np.inf, 0.0]], np.float32)), "contains NaN or Inf"),
    "beyond float32": (
        npy_bytes(np.array([[1.0, 1e39]])),
        "NaN or Inf (1 values as float32, first at frame 0, dim 1)",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_kind_of_bad_motion_file_is_named_with_what_is_wrong(tmp_path, case):
    data, message = CASES[case]
    path = tmp_path / "bad.npy"
    path.write_bytes(data)
    for mmap in (False, True):
        with pytest.raises(BadMotionFile) as err:
            read_motion(path, mmap=mmap)
        assert str(err.value).startswith(f"{path} ") and message in err.value.reason, str(err.value)
    assert message in check_motion_file(path)


def test_an_absurd_shape_is_rejected_from_the_file_size_without_allocating(tmp_path):
    path = tmp_path / "absurd.npy"
    path.write_bytes(CASES["absurd shape"][0])
    tracemalloc.start()
    try:
        with pytest.raises(BadMotionFile, match="claims shape"):
            read_motion(path)
        assert tracemalloc.get_traced_memory()[1] < 1 << 20
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("dtype", ["<f4", ">f4", ">f8", "<f2"])
@pytest.mark.parametrize("fortran", [False, True])
def test_big_endian_half_and_fortran_order_files_read_as_np_load_does(tmp_path, dtype, fortran):
    x = np.arange(15, dtype=dtype).reshape(5, 3)
    path = tmp_path / "ok.npy"
    np.save(path, np.asfortranarray(x) if fortran else x)
    for mmap in (False, True):
        np.testing.assert_array_equal(read_motion(path, mmap=mmap), x)
    assert (
        check_motion_file(path, 3) is None and check_motion_file(path, 4) == "has feature dim 3, expected 4"
    )


def test_the_pickle_guard_catches_unpickling_and_object_arrays_are_refused_without_it(tmp_path):
    path = tmp_path / "objects.npy"
    path.write_bytes(OBJECTS)
    with pytest.raises(PickleInvoked):
        np.load(path, allow_pickle=True)  # the guard works: numpy would unpickle here
    for mmap in (False, True):
        with pytest.raises(BadMotionFile, match=r"objects\.npy holds Python objects \(it needs pickle"):
            read_motion(path, mmap=mmap)
    assert "needs pickle" in check_motion_file(path)
    with pytest.raises(MotionDataError, match=r"objects\.npy holds Python objects \(it needs pickle"):
        read_stats_file(path, None)


def test_a_missing_or_special_file_is_named_and_never_opened_blocking(tmp_path):
    fifo = tmp_path / "fifo.npy"
    os.mkfifo(fifo)
    with time_limit():  # opening a FIFO for reading would block forever
        assert check_motion_file(fifo) == "is not a regular file, expected a .npy file"
    assert check_motion_file(tmp_path / "nope.npy") == "does not exist"
    with pytest.raises(BadMotionFile, match=r"nope\.npy does not exist"):
        read_motion(tmp_path / "nope.npy")
