"""Reading and writing the CSV recordings: round trips, tolerated layouts, errors, atomic writes."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest

from nima_app.recording_csv import (
    OUTPUT_COLUMNS,
    REQUIRED,
    RecordingError,
    read_recording,
    write_all_atomically,
    write_atomically,
    write_recording,
    write_rendered,
)

HEADER = ",".join(REQUIRED)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8", newline="")
    return path


def sample(n: int = 50, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1e-4, 1e-3, n))
    pos = rng.normal(0.0, 0.01, (n, 3))
    force = rng.normal(0.0, 2.0, (n, 3))
    held = rng.integers(0, 2, n)
    phase = np.array([("free", "contact", "hold")[i % 3] for i in range(n)])
    return t, pos, force, held, phase


# --------------------------------------------------------------------------- round trips


def test_round_trip_with_held_phase_and_extra_columns(tmp_path: Path) -> None:
    t, pos, force, held, phase = sample()
    extra = {"true_fz_n": force[:, 2] * 0.5}
    path = tmp_path / "rec.csv"
    write_recording(path, t, pos, force, held, phase, extra)
    with open(path, newline="") as h:
        assert next(csv.reader(h)) == [*REQUIRED, "held", "phase", "true_fz_n"]
    rec = read_recording(path)
    assert np.array_equal(rec.t_s, t), "time is written exactly"
    np.testing.assert_allclose(rec.pos_m, pos, rtol=1e-8, atol=0)  # 9 significant digits
    np.testing.assert_allclose(rec.force_n, force, rtol=1e-5, atol=0)  # 6 significant digits
    assert rec.held is not None and rec.held.dtype == bool and np.array_equal(rec.held, held.astype(bool))
    assert rec.phase is not None and rec.phase.tolist() == phase.tolist()
    assert rec.pos_m.shape == rec.force_n.shape == (len(t), 3)


def test_round_trip_without_optional_columns(tmp_path: Path) -> None:
    t, pos, force, _, _ = sample(10)
    path = tmp_path / "rec.csv"
    write_recording(path, t, pos, force)
    rec = read_recording(path)
    assert rec.held is None and rec.phase is None
    assert np.array_equal(rec.t_s, t)


def test_write_rendered_layout(tmp_path: Path) -> None:
    t = np.array([0.0, 0.0005, 0.001])
    force = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 1.5], [1e-7, 3.0, -8.0]])
    orders = np.array([[0, 0, 0], [1, 2, 5], [3, 3, 3]])
    path = tmp_path / "out.csv"
    write_rendered(path, t, force, orders)
    with open(path, newline="") as h:
        rows = list(csv.reader(h))
    assert rows[0] == list(OUTPUT_COLUMNS)
    data = np.array(rows[1:], dtype=float)
    assert np.array_equal(data[:, 0], t)
    np.testing.assert_allclose(data[:, 1:4], force, rtol=1e-5)
    assert rows[2][4:] == ["1", "2", "5"]
    assert os.listdir(tmp_path) == ["out.csv"]


# --------------------------------------------------------------------------- layouts that are accepted


def test_blank_lines_are_skipped_and_rows_are_named_by_file_line(tmp_path: Path) -> None:
    path = write(tmp_path / "r.csv", f"{HEADER}\n\n0,0,0,0,1,2,3\n   \n,,,,,,\n\n0.1,0,0,0,4,5,6\n\n")
    rec = read_recording(path)
    assert rec.t_s.tolist() == [0.0, 0.1]
    assert rec.force_n.tolist() == [[1, 2, 3], [4, 5, 6]]
    bad = write(tmp_path / "bad.csv", f"{HEADER}\n\n0,0,0,0,1,2,3\n\n0.1,0,0,0,x,5,6\n")
    with pytest.raises(RecordingError, match=r"row 5, column fx_n"):
        read_recording(bad)


def test_utf8_bom_crlf_spaces_and_quotes(tmp_path: Path) -> None:
    """A spreadsheet export: BOM, CRLF, spaces around names and cells, quoted numbers."""
    text = ' t_s , x_m,y_m,z_m,fx_n,fy_n,"fz_n",held\r\n 0 ,0,0,0,"1.5",2,3, 1 \r\n0.5,0,0,0,4,5,6,0.0\r\n'
    path = tmp_path / "r.csv"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    rec = read_recording(path)
    assert rec.t_s.tolist() == [0.0, 0.5]
    assert rec.force_n[0].tolist() == [1.5, 2.0, 3.0]
    assert rec.held is not None and rec.held.tolist() == [True, False]


def test_columns_in_any_order_and_extra_columns_ignored(tmp_path: Path) -> None:
    path = write(tmp_path / "r.csv", "note,fz_n,fy_n,fx_n,z_m,y_m,x_m,t_s,junk\nhello,3,2,1,0.3,0.2,0.1,0,nan\n,6,5,4,0,0,0,1,abc\n")
    rec = read_recording(path)
    assert rec.t_s.tolist() == [0.0, 1.0]
    assert rec.pos_m[0].tolist() == [0.1, 0.2, 0.3]
    assert rec.force_n[1].tolist() == [4.0, 5.0, 6.0]


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "body, pattern",
    [
        ("0,0,0,0,1,2\n", r"row 2: 6 fields, header has 7"),
        ("0,0,0,0,1,2,3\n0.1,0\n", r"row 3: 2 fields, header has 7"),
        ("0,0,0,0,1,2,nan\n", r"row 2, column fz_n: not finite"),
        ("0,0,0,0,1,2,3\n0.1,inf,0,0,1,2,3\n", r"row 3, column x_m: not finite"),
        ("0,0,0,0,1,2,3\n0.1,0,0,0,1,2,three\n", r"row 3, column fz_n: not a number: 'three'"),
        ("0,0,0,0,1,2,3\n0,0,0,0,1,2,3\n", r"row 3, column t_s: time not increasing"),
        ("1,0,0,0,1,2,3\n0.5,0,0,0,1,2,3\n", r"row 3, column t_s: time not increasing"),
    ],
)
def test_bad_rows_name_row_and_column(tmp_path: Path, body: str, pattern: str) -> None:
    path = write(tmp_path / "r.csv", f"{HEADER}\n{body}")
    with pytest.raises(RecordingError, match=pattern):
        read_recording(path)


@pytest.mark.parametrize("value", ["0.5", "2", "-1", "yes", ""])
def test_held_must_be_0_or_1(tmp_path: Path, value: str) -> None:
    path = write(tmp_path / "r.csv", f"{HEADER},held\n0,0,0,0,1,2,3,1\n0.1,0,0,0,1,2,3,{value}\n")
    with pytest.raises(RecordingError, match=r"row 3, column held"):
        read_recording(path)


@pytest.mark.parametrize(
    "content, pattern",
    [
        (b"", r"empty file"),
        (b"\xef\xbb\xbf", r"empty file"),
        (f"{HEADER}\n".encode(), r"no data rows"),
        (f"{HEADER}\n\n\n".encode(), r"no data rows"),
        (b"t_s,x_m,y_m,z_m,fx_n,fy_n\n0,0,0,0,0,0\n", r"missing column\(s\) fz_n"),
        ("\ufeff\ufefft_s,x_m,y_m,z_m,fx_n,fy_n,fz_n\n".encode(), r"missing column\(s\) t_s"),
        (b"t_s,x_m\xff\n", r"not a CSV file"),
        (f"{HEADER}\n0,0,0,0,0,0,0\n0.1,0,\xff,0,0,0,0\n".encode("latin-1"), r"not a CSV file"),
    ],
)
def test_bad_files(tmp_path: Path, content: bytes, pattern: str) -> None:
    path = tmp_path / "r.csv"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=pattern):
        read_recording(path)


def test_unreadable_paths(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"cannot read"):
        read_recording(tmp_path / "missing.csv")
    with pytest.raises(RecordingError, match=r"cannot read"):
        read_recording(tmp_path)


def test_recording_error_is_a_value_error() -> None:
    assert issubclass(RecordingError, ValueError)


# --------------------------------------------------------------------------- atomic writes


def test_write_atomically_replaces_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "out.txt"
    path.write_text("old")
    write_atomically(path, lambda h: h.write("new"))
    assert path.read_text() == "new"
    assert os.listdir(tmp_path) == ["out.txt"]


def test_write_atomically_relative_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    write_atomically("out.txt", lambda h: h.write("x"))
    assert (tmp_path / "out.txt").read_text() == "x"
    assert os.listdir(tmp_path) == ["out.txt"]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
@pytest.mark.parametrize("existing", [False, True])
def test_write_atomically_writer_raises(tmp_path: Path, error: type[BaseException], existing: bool) -> None:
    path = tmp_path / "out.txt"
    if existing:
        path.write_text("old")

    def writer(handle) -> None:
        handle.write("partial" * 1000)
        raise error("boom")

    with pytest.raises(error):
        write_atomically(path, writer)
    assert os.listdir(tmp_path) == (["out.txt"] if existing else [])
    if existing:
        assert path.read_text() == "old"


def test_write_atomically_missing_directory_names_the_path(tmp_path: Path) -> None:
    target = tmp_path / "nope" / "out.txt"
    with pytest.raises(OSError) as info:
        write_atomically(target, lambda h: h.write("x"))
    assert info.value.filename == str(target)
    assert os.listdir(tmp_path) == []


def test_write_all_atomically_is_all_or_nothing(tmp_path: Path) -> None:
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")

    def fail(handle) -> None:
        raise RuntimeError("second writer fails")

    with pytest.raises(RuntimeError):
        write_all_atomically([(a, lambda h: h.write("new a")), (b, fail)])
    assert a.read_text() == "old a" and not b.exists()
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]

    with pytest.raises(OSError):
        write_all_atomically([(a, lambda h: h.write("new a")), (tmp_path / "nope" / "b.txt", lambda h: h.write("b"))])
    assert a.read_text() == "old a"
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]

    write_all_atomically([(a, lambda h: h.write("new a")), (b, lambda h: h.write("new b"))])
    assert (a.read_text(), b.read_text()) == ("new a", "new b")
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt"]


def test_written_files_honour_the_umask(tmp_path) -> None:
    import os
    import stat

    from nima_app.recording_csv import write_atomically

    old = os.umask(0o022)
    try:
        write_atomically(tmp_path / "a.txt", lambda h: h.write("x"))
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o644
