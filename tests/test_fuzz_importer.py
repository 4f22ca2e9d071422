"""Fuzzing the published-data importer and the archive upload (hypothesis).

A small real tree (subject 2 of every experiment, copied from the published data set, with
the published order lists) is mangled; every mangled file must be refused with an error that
names it, with nothing written to the database, and the harmless variants (CRLF, tabs,
commas, exponent spellings, 1e308) must import the same values as the published files.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import stat
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import func, select

from app.domain import published as fmt
from app.services import archive
from app.services.importer import import_published
from app.services.published_reader import PublishedDataError, read_published
from app.storage import repo
from app.storage.models import Base

SUBJECT = 2
FUZZ = settings(
    max_examples=int(os.environ.get("APP_FUZZ_IMPORTER_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def small_tree(tmp_path_factory, published_dir) -> Path:
    """subject_2 of each experiment with the published order lists: 24 episodes."""
    dst = tmp_path_factory.mktemp("small") / "data"
    for rel in (
        f"{fmt.HUMAN_FEATURE}/random_collect/subject_{SUBJECT}",
        f"{fmt.HUMAN_FEATURE}/guided_collect/subject_{SUBJECT}",
        f"{fmt.ROBOT_FACTOR}/subject_{SUBJECT}",
        f"{fmt.EVALUATION}/subject_{SUBJECT}",
    ):
        shutil.copytree(published_dir / rel, dst / rel)
    for rel in (
        f"{fmt.ROBOT_FACTOR}/factor_orders_list.csv",
        f"{fmt.ROBOT_FACTOR}/mode_orders_list.csv",
        f"{fmt.EVALUATION}/baseline_orders_list.csv",
    ):
        shutil.copy(published_dir / rel, dst / rel)
    return dst


def recording_files(tree: Path) -> list[str]:
    return sorted(
        p.relative_to(tree).as_posix() for p in tree.rglob("*.csv") if p.name in fmt.RECORDING_FILES
    )


def order_files() -> list[str]:
    return [
        f"{fmt.ROBOT_FACTOR}/factor_orders_list.csv",
        f"{fmt.ROBOT_FACTOR}/mode_orders_list.csv",
        f"{fmt.EVALUATION}/baseline_orders_list.csv",
    ]


def table_counts(db) -> dict[str, int]:
    with db.read() as s:
        return {
            t.name: s.scalar(select(func.count()).select_from(t))
            for t in Base.metadata.sorted_tables
        }


def fresh_copy(tree: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(tree, dst)
    return dst


def db_arrays(db) -> dict[str, dict[str, np.ndarray]]:
    """Imported arrays keyed by the episode's source (folder#index)."""
    out = {}
    with db.read() as s:
        for sid in s.scalars(select(repo.Study.id)):
            for info, arrays in repo.iter_study_episodes(s, sid):
                out[info.source] = arrays
    return out


# -- the valid tree --------------------------------------------------------------------------


def test_small_tree_imports_the_published_values(db, small_tree, published):
    summary = import_published(db, small_tree)
    # Oracle: the whole published data set, read independently of this copy.
    expected = {
        f"{e.folder}#{e.index_in_file + 1}": e for e in published.episodes if e.subject == SUBJECT
    }
    assert sum(summary.created.values()) == len(expected) > 20
    got = db_arrays(db)
    assert set(got) == set(expected)
    for src, ep in expected.items():
        for k in ("observation", "human_hand", "joints", "robot_hand", "robot_ori"):
            np.testing.assert_array_equal(got[src][k], ep.arrays[k])


# -- mangled recording files: refused, nothing written ---------------------------------------


def _lines(text: str) -> list[str]:
    return text.split("\n")


def _cells(line: str) -> list[str]:
    return [c for c in re.split(r"[\s,]+", line) if c]


def _replace_first(ls: list[str], i: int, cell: str) -> None:
    ls[i] = " ".join([cell, *_cells(ls[i])[1:]])


MUTATIONS = {
    "truncate_row": lambda ls, i, w: ls.__setitem__(i, " ".join(_cells(ls[i])[:-1])),
    "delete_row": lambda ls, i, w: ls.pop(i),
    "duplicate_row": lambda ls, i, w: ls.insert(i, ls[i]),
    "semicolons": lambda ls, i, w: ls.__setitem__(i, ";".join(_cells(ls[i]))),
    "nan_cell": lambda ls, i, w: _replace_first(ls, i, "nan"),
    "inf_cell": lambda ls, i, w: _replace_first(ls, i, "inf"),
    "minus_inf_cell": lambda ls, i, w: _replace_first(ls, i, "-inf"),
    "overflow_cell": lambda ls, i, w: _replace_first(ls, i, "1e400"),
    "all_overflow": lambda ls, i, w: ls.__setitem__(i, " ".join(["1e400"] * len(_cells(ls[i])))),
    "all_minus_inf": lambda ls, i, w: ls.__setitem__(i, " ".join(["-inf"] * len(_cells(ls[i])))),
    "extra_column": lambda ls, i, w: ls.__setitem__(i, ls[i] + " 0.5"),
    "word_cell": lambda ls, i, w: _replace_first(ls, i, w),
    "blank_line": lambda ls, i, w: ls.insert(i, ""),
}
BAD_WORDS = st.sampled_from(["x", "1_0", "١٢", "0x1p3", "1e", "--1", "1.2.3", "∞", "nan(1)"])


@FUZZ
@given(data=st.data())
def test_mangled_recording_is_refused_and_writes_nothing(db, small_tree, tmp_path, data):
    before = table_counts(db)
    tree = fresh_copy(small_tree, tmp_path / "data")
    rel = data.draw(st.sampled_from(recording_files(tree)), label="file")
    path = tree / rel
    kind = data.draw(
        st.sampled_from([*MUTATIONS, "empty", "delete", "non_utf8", "marker_only"]), label="kind"
    )
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "delete":
        path.unlink()
    elif kind == "non_utf8":
        raw = path.read_bytes()
        at = data.draw(st.integers(0, len(raw)), label="at")
        bad = data.draw(st.sampled_from([b"\xff", b"\x80", b"\xc3(", b"\xed\xa0\x80"]))
        path.write_bytes(raw[:at] + bad + raw[at:])
    elif kind == "marker_only":
        path.write_text(" ".join(["inf"] * fmt.RECORDING_FILES[path.name][0]) + "\n")
    else:
        lines = _lines(path.read_text())
        body = [i for i, ln in enumerate(lines) if ln.strip()]
        # Row 1 is a marker; the mutations that need a data row pick one of the others.
        i = data.draw(st.sampled_from(body if kind in ("delete_row", "blank_line") else body[1:]))
        MUTATIONS[kind](lines, i, data.draw(BAD_WORDS))
        path.write_text("\n".join(lines))
    with pytest.raises(PublishedDataError) as e:
        import_published(db, tree)
    assert rel in str(e.value) or rel.rsplit("/", 1)[0] in str(e.value), str(e.value)
    assert table_counts(db) == before


@FUZZ
@given(data=st.data())
def test_mangled_order_list_is_refused(db, small_tree, tmp_path, data):
    before = table_counts(db)
    tree = fresh_copy(small_tree, tmp_path / "data")
    rel = data.draw(st.sampled_from(order_files()), label="file")
    path = tree / rel
    rows = [r.split() for r in path.read_text().splitlines() if r.strip()]
    r = data.draw(st.integers(0, len(rows) - 1), label="row")
    kind = data.draw(st.sampled_from(["dup", "extra", "drop", "word", "big", "empty", "gone"]))
    if kind == "dup":  # no longer a permutation / a normal-diversion pair
        rows[r][1] = rows[r][0]
    elif kind == "extra":
        rows[r].append("0")
    elif kind == "drop":
        rows[r].pop()
    elif kind == "word":
        rows[r][0] = data.draw(BAD_WORDS)
    elif kind == "big":
        rows[r][0] = "9" * 5000  # past int()'s digit limit: must still be a clean refusal
    if kind == "empty":
        path.write_text("")
    elif kind == "gone":
        path.unlink()
    else:
        path.write_text("".join(" ".join(row) + "\n" for row in rows))
    with pytest.raises(PublishedDataError, match=rel):
        import_published(db, tree)
    assert table_counts(db) == before


@pytest.mark.parametrize("name", ["subject_0", "subject_02", "subject_x"])
def test_ambiguous_subject_folder_is_refused(db, small_tree, tmp_path, name):
    tree = fresh_copy(small_tree, tmp_path / "data")
    src = tree / fmt.EVALUATION / f"subject_{SUBJECT}"
    shutil.copytree(src, src.parent / name)
    with pytest.raises(PublishedDataError, match=f"{fmt.EVALUATION}/{name}: unexpected folder"):
        import_published(db, tree)


def test_leading_zero_factor_folder_is_refused(db, small_tree, tmp_path):
    tree = fresh_copy(small_tree, tmp_path / "data")
    sub = tree / fmt.ROBOT_FACTOR / f"subject_{SUBJECT}"
    (sub / "factor_1").rename(sub / "factor_01")
    with pytest.raises(PublishedDataError, match="factor_01: unexpected folder"):
        import_published(db, tree)


# -- harmless variants: the same values --------------------------------------------------------


def _respell(text: str, style: str) -> str:
    out = []
    for line in text.splitlines():
        cells = _cells(line)
        if style == "exponent" and cells[0] != "inf":
            cells = [f"{float(c):.17E}" for c in cells]
        elif style == "plus" and cells[0] != "inf":
            cells = ["+" + c if not c.startswith("-") else c for c in cells]
        elif style == "upper_inf" and cells[0] == "inf":
            cells = ["Inf"] * len(cells)
        sep = {"tab": "\t", "comma": ",", "spaces": "  "}.get(style, " ")
        out.append(sep.join(cells) + ("   " if style == "trailing" else ""))
    end = "\r\n" if style == "crlf" else "\n"
    return end.join(out) + ("" if style == "no_final_newline" else end)


STYLES = ["crlf", "tab", "comma", "spaces", "exponent", "plus", "upper_inf", "trailing"]


@settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck))
@given(style=st.sampled_from([*STYLES, "no_final_newline"]), pick=st.integers(0, 10**6))
def test_harmless_variants_import_the_same_values(small_tree, published, tmp_path, style, pick):
    tree = fresh_copy(small_tree, tmp_path / "data")
    files = recording_files(tree)
    rel = files[pick % len(files)]
    path = tree / rel
    path.write_text(_respell(path.read_text(), style), newline="")
    got = read_published(tree)
    want = {(e.folder, e.index_in_file): e for e in published.episodes if e.subject == SUBJECT}
    assert len(got.episodes) == len(want)
    for e in got.episodes:
        for k, arr in e.arrays.items():
            np.testing.assert_array_equal(arr, want[(e.folder, e.index_in_file)].arrays[k])


def test_huge_finite_values_import_as_they_are(db, small_tree, tmp_path):
    tree = fresh_copy(small_tree, tmp_path / "data")
    rel = f"{fmt.EVALUATION}/subject_{SUBJECT}/wizard_of_oz/expert_actions.csv"
    lines = (tree / rel).read_text().splitlines()
    lines[1] = " ".join(["1e308", "-1.7976931348623157e308", *lines[1].split()[2:]])
    (tree / rel).write_text("\n".join(lines) + "\n")
    import_published(db, tree)
    joints = db_arrays(db)[f"{fmt.EVALUATION}/subject_{SUBJECT}/wizard_of_oz#1"]["joints"]
    assert joints[0, 0] == 1e308 and joints[0, 1] == -1.7976931348623157e308


# -- archives: safe extraction and its limits --------------------------------------------------


def zip_of(tree: Path, prefix: str = "") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(tree.rglob("*")):
            zf.write(p, prefix + p.relative_to(tree).as_posix())
    return buf.getvalue()


def tar_of(tree: Path, mode: str = "w:xz", prefix: str = "") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for p in sorted(tree.rglob("*")):
            tf.add(p, prefix + p.relative_to(tree).as_posix(), recursive=False)
    return buf.getvalue()


def tar_with(members: list[tuple[tarfile.TarInfo, bytes | None]], mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def zip_with(members: list[tuple[str, bytes]], attr: int | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            if attr is not None:
                info.external_attr = attr << 16
            zf.writestr(info, data)
    return buf.getvalue()


def extract(raw: bytes, dest: Path, limits: archive.Limits = archive.Limits()) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    archive.extract(io.BytesIO(raw), dest, limits)


def files_under(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if p.is_file()]


@pytest.mark.parametrize(
    "name,message",
    [
        ("../evil.txt", "'..' component"),
        ("data/../../evil.txt", "'..' component"),
        ("/tmp/evil.txt", "absolute path"),
        ("C:/evil.txt", "absolute path"),
        ("data\\..\\evil.txt", "backslash"),
    ],
)
@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_escaping_member_names_are_refused(tmp_path, name, message, kind):
    if kind == "zip":
        raw = zip_with([("ok.txt", b"1"), (name, b"evil")])
    else:
        raw = tar_with([(tarfile.TarInfo("ok.txt"), b"1"), (tarfile.TarInfo(name), b"evil")])
    with pytest.raises(archive.ArchiveError, match=message):
        extract(raw, tmp_path / "out")
    assert not (tmp_path / "evil.txt").exists() and not Path("/tmp/evil.txt").exists()


@FUZZ
@given(
    parts=st.lists(
        st.sampled_from(["..", ".", "", "a", "b", "/", "\\", "\x00", "C:", "ü", "..."]),
        min_size=1,
        max_size=6,
    )
)
def test_fuzzed_member_names_never_escape(tmp_path_factory, parts):
    base = tmp_path_factory.mktemp("names")
    name = "/".join(parts) if parts[0] != "/" else "/" + "/".join(parts[1:])
    with contextlib.suppress(archive.ArchiveError):
        extract(zip_with([(name, b"x")]) if "\x00" not in name else b"", base / "out")
    for p in files_under(base):
        assert p.resolve().is_relative_to((base / "out").resolve()), p


def test_links_and_devices_are_refused(tmp_path):
    cases = []
    for kind, what in (
        (tarfile.SYMTYPE, "symbolic link"),
        (tarfile.LNKTYPE, "hard link"),
        (tarfile.CHRTYPE, "not a regular file"),
        (tarfile.FIFOTYPE, "not a regular file"),
    ):
        info = tarfile.TarInfo("data/link")
        info.type, info.linkname = kind, "/etc/passwd"
        cases.append((tar_with([(info, None)]), what))
    cases.append((zip_with([("data/link", b"/etc/passwd")], attr=stat.S_IFLNK | 0o777), "link"))
    cases.append((zip_with([("data/fifo", b"")], attr=stat.S_IFIFO | 0o644), "not a regular"))
    for raw, what in cases:
        with pytest.raises(archive.ArchiveError, match=what):
            extract(raw, tmp_path / "out")
        assert files_under(tmp_path / "out") == []


def test_duplicate_members_and_file_folder_clashes_are_refused(tmp_path):
    with pytest.raises(archive.ArchiveError, match="appears twice"):
        extract(zip_with([("a.txt", b"1"), ("./a.txt", b"2")]), tmp_path / "dup")
    with pytest.raises(archive.ArchiveError, match="cannot write|both a file and a folder"):
        extract(zip_with([("a", b"1"), ("a/b", b"2")]), tmp_path / "clash")


def test_limit_members_fires(tmp_path):
    members = [(f"f{i}.txt", b"1") for i in range(6)]
    with pytest.raises(archive.ArchiveTooLarge, match="more than 5"):
        extract(zip_with(members), tmp_path / "z", archive.Limits(members=5))
    tar = tar_with([(tarfile.TarInfo(n), d) for n, d in members])
    with pytest.raises(archive.ArchiveTooLarge, match="more than 5 entries"):
        extract(tar, tmp_path / "t", archive.Limits(members=5))
    assert archive.MAX_MEMBERS >= 1056  # the published data set fits


def test_limit_total_bytes_fires_on_declared_sizes(tmp_path):
    limits = archive.Limits(total_bytes=1000, ratio_floor=10**9)
    raw = zip_with([("a.bin", b"a" * 600), ("b.bin", b"b" * 600)])
    with pytest.raises(archive.ArchiveTooLarge, match="declared extracted size"):
        extract(raw, tmp_path / "z", limits)
    assert files_under(tmp_path / "z") == []  # a zip is checked before anything is written
    tar = tar_with([(tarfile.TarInfo("a.bin"), b"a" * 600), (tarfile.TarInfo("b.bin"), b"b" * 600)])
    with pytest.raises(archive.ArchiveTooLarge, match="above the limit of 1000"):
        extract(tar, tmp_path / "t", limits)
    assert sum(p.stat().st_size for p in files_under(tmp_path / "t")) <= 1000


def test_zip_that_lies_about_its_size_stops_at_the_declared_size(tmp_path):
    raw = bytearray(zip_with([("a.bin", b"\0" * 100_000)]))
    # Patch the central directory's uncompressed size down to 10 bytes.
    cd = raw.rindex(b"PK\x01\x02")
    raw[cd + 24 : cd + 28] = (10).to_bytes(4, "little")
    loc = raw.index(b"PK\x03\x04")
    raw[loc + 22 : loc + 26] = (10).to_bytes(4, "little")
    with pytest.raises(archive.ArchiveError):
        extract(bytes(raw), tmp_path / "z")
    assert sum(p.stat().st_size for p in files_under(tmp_path / "z")) <= 10


def test_limit_ratio_fires_for_zip_and_tar_bombs(tmp_path):
    bomb = b"\0" * (2 * archive.RATIO_FLOOR_BYTES)
    with pytest.raises(archive.ArchiveError, match="possible zip bomb"):
        extract(zip_with([("bomb.bin", bomb)]), tmp_path / "z")
    assert files_under(tmp_path / "z") == []
    with pytest.raises(archive.ArchiveError, match="possible zip bomb"):
        extract(tar_with([(tarfile.TarInfo("bomb.bin"), bomb)], "w:gz"), tmp_path / "t")
    # Stopped early: the floor plus at most one chunk was written.
    written = sum(p.stat().st_size for p in files_under(tmp_path / "t"))
    assert written <= archive.RATIO_FLOOR_BYTES + archive.CHUNK


def test_the_published_data_set_is_within_every_limit(tmp_path, published_dir):
    raw = tar_of(published_dir, "w:gz", prefix="data/")
    assert len(raw) < archive.MAX_UPLOAD_BYTES
    root = archive.extract_published(io.BytesIO(raw), tmp_path)
    assert root == tmp_path / "data"
    assert len(files_under(root)) == len([p for p in published_dir.rglob("*") if p.is_file()])


def test_garbage_is_refused(tmp_path):
    for raw in (b"", b"not an archive at all", b"PK\x03\x04 broken", b"\x1f\x8b\x08 broken"):
        with pytest.raises(archive.ArchiveError):
            extract(raw, tmp_path / "g")


# -- the upload endpoint ------------------------------------------------------------------------


@pytest.fixture
def client(db, client_for):
    return client_for(db)


def upload(client, raw: bytes, name: str = "data.zip"):
    return client.post("/api/import", files={"archive": (name, raw, "application/octet-stream")})


@pytest.mark.parametrize("fmt_", ["zip", "tar.gz", "tar.xz"])
def test_upload_imports_like_the_cli(client, db, small_tree, fmt_):
    raw = {
        "zip": lambda: zip_of(small_tree),
        "tar.gz": lambda: tar_of(small_tree, "w:gz", prefix="pub/"),
        "tar.xz": lambda: tar_of(small_tree, "w:xz"),
    }[fmt_]()
    r = upload(client, raw, f"data.{fmt_}")
    assert r.status_code == 200, r.text
    body = r.json()
    by = {(c["study_kind"], c["condition"]): c["episodes"] for c in body["created"]}
    assert by[("evaluation", "wizard_of_oz")] == 1
    assert by[("rbf_interpretation", "normal")] == by[("rbf_interpretation", "diversion")] == 6
    assert body["episodes_created"] == sum(by.values()) and body["unchanged"] == 0
    again = upload(client, raw).json()
    assert again["episodes_created"] == 0 and again["unchanged"] == body["episodes_created"]


def test_upload_bad_file_names_file_and_line_and_writes_nothing(client, db, small_tree, tmp_path):
    tree = fresh_copy(small_tree, tmp_path / "data")
    rel = f"{fmt.HUMAN_FEATURE}/guided_collect/subject_{SUBJECT}/expert_actions.csv"
    lines = (tree / rel).read_text().splitlines()
    lines[3] = "1 2 3"
    (tree / rel).write_text("\n".join(lines) + "\n")
    before = table_counts(db)
    r = upload(client, zip_of(tree))
    assert r.status_code == 422
    assert r.json()["detail"] == f"{rel}: line 4: expected 6 columns, found 3"
    assert table_counts(db) == before


@pytest.mark.parametrize(
    "raw,status,message",
    [
        (b"garbage", 422, "not a zip or tar archive"),
        (zip_with([("../x", b"1")]), 422, "'..' component"),
        (zip_with([("data/readme.txt", b"1")]), 422, "holds no human_feature_experiment"),
        (zip_with([("bomb", b"\0" * (2 * archive.RATIO_FLOOR_BYTES))]), 422, "zip bomb"),
    ],
)
def test_upload_refuses_bad_archives(client, db, raw, status, message):
    before = table_counts(db)
    r = upload(client, raw)
    assert r.status_code == status and message in r.json()["detail"], r.text
    assert table_counts(db) == before


def test_upload_limit_fires_on_length_and_on_counted_bytes(client, monkeypatch):
    monkeypatch.setattr(archive, "MAX_UPLOAD_BYTES", 4096)
    r = upload(client, b"\0" * 8192)
    assert r.status_code == 413 and "Content-Length" in r.json()["detail"]
    # No Content-Length (chunked): the bytes are counted as they arrive.
    body = (
        b"--b\r\nContent-Disposition: form-data; name=archive; filename=a.zip\r\n\r\n"
        + b"\0" * 8192
        + b"\r\n--b--\r\n"
    )
    r = client.post(
        "/api/import",
        content=iter([body[i : i + 1024] for i in range(0, len(body), 1024)]),
        headers={"Content-Type": "multipart/form-data; boundary=b"},
    )
    assert r.status_code == 413 and "upload larger than the limit" in r.json()["detail"]


def test_upload_needs_login_and_csrf(db, client_for, small_tree):
    anon = client_for(db, role=None)
    assert upload(anon, b"x").status_code == 401
    c = client_for(db)
    del c.headers["X-CSRF-Token"]
    assert upload(c, b"x").status_code == 403


def test_zip_with_an_unreadable_compression_method_is_refused(tmp_path):
    import io
    import zipfile

    from app.services.archive import ArchiveError, extract

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("a.csv", "inf inf\n")
    raw = bytearray(buf.getvalue())
    # Rewrite the method field (offset 8 local header, 10 central directory) to 9: deflate64.
    local = raw.find(b"PK\x03\x04")
    central = raw.find(b"PK\x01\x02")
    raw[local + 8 : local + 10] = (9).to_bytes(2, "little")
    raw[central + 10 : central + 12] = (9).to_bytes(2, "little")
    (tmp_path / "out").mkdir()
    with pytest.raises(ArchiveError, match="compression method 9"):
        extract(io.BytesIO(bytes(raw)), tmp_path / "out")
