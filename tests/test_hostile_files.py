"""Hostile mission and config files (security issue, part 3a): each is refused with exit status 2 and one
bounded line on stderr, before any expensive work, and the loader raises nothing but MissionError for
any input at all (hypothesis). The limits are docs/missions.md's "Limits"; flight/safe_yaml.py and the
top of flight/mission.py hold them."""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import tempfile
import tracemalloc
from pathlib import Path

import open3d as o3d  # noqa: F401 - imported once here, so that no fuzz example pays for it
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight import mission as mission_module
from flight import safe_yaml
from flight.mission import Mission, MissionError, load_mission, parse_mission
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO, SHIPPED_MISSIONS, mission_text

MESSAGE_LIMIT = mission_module.MAX_MESSAGE_CHARS  # 500
STDERR_LIMIT = MESSAGE_LIMIT + 40  # the command's own prefix ("error: invalid mission: ")
SUBPROCESS_TIMEOUT_S = 60.0  # generous: the caps are what is asserted, not the time

# ---------------------------------------------------------------------------------------------------
# The hostile files


def _nest(n: int) -> str:
    return "[" * n + "]" * n


BILLION_LAUGHS = (  # the classic, 9 levels of 9 aliases: 9^9 strings once expanded
    'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    + "".join(f"{c}: &{c} [{','.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True))
)

# name -> (the file's bytes, words the message must hold)
HOSTILE: dict[str, tuple[bytes, str]] = {
    "alias_bomb": (BILLION_LAUGHS.encode(), "more than 100,000 YAML nodes"),
    "alias_bomb_in_a_mission": (
        (mission_text() + BILLION_LAUGHS.replace("a: &a", "aa: &a")).encode(),
        "more than 100,000 YAML nodes",
    ),
    "too_many_aliases": (("x: &x 1\ny: [" + ", ".join(["*x"] * 1001) + "]\n").encode(), "more than 1,000 YAML aliases"),
    "alias_cycle": (b"a: &a [1, *a]\n", "a cycle"),
    "merge_cycle": (b"a: &a {<<: *a}\n", "a cycle"),
    "deep_flow_nesting": (("start: " + _nest(100_000) + "\n").encode(), "nested more than 32 levels"),
    "deep_block_nesting": ("".join(" " * i + f"k{i}:\n" for i in range(200)).encode(), "nested more than 32 levels"),
    "deep_via_alias": (
        ("a: &a " + _nest(20) + "\nb: " + "[" * 20 + "*a" + "]" * 20 + "\n").encode(),
        "nested more than 32 levels",
    ),
    "list_as_key": ((mission_text() + "[1, 2]: 3\n").encode(), "cannot be a mapping key"),
    "mapping_as_key": ((mission_text() + "? {a: 1}\n: 3\n").encode(), "cannot be a mapping key"),
    "alias_to_list_as_key": (b"x: &k [1]\n*k : 2\n", "cannot be a mapping key"),
    "duplicate_key": ((mission_text() + "timeout_s: 5\n").encode(), "duplicate key 'timeout_s'"),
    "nul_in_comment": ((mission_text() + "# a comment \x00 with a NUL\n").encode(), "'\\x00' (U+0000)"),
    "bel_in_value": (mission_text().replace("name: test", "name: te\x07st").encode(), "'\\x07' (U+0007)"),
    "esc_in_comment": ((mission_text() + "# \x1b[31mred\n").encode(), "U+001B"),
    "del_char": ((mission_text() + "# \x7f\n").encode(), "U+007F"),
    "c1_nel": ((mission_text() + "# \u0085\n").encode(), "U+0085"),
    "not_utf8": ((mission_text() + "# \xff\xfe latin-1\n").encode("latin-1"), "not UTF-8"),
    "too_big": ((mission_text() + "#" + "x" * (1 << 20) + "\n").encode(), "larger than the limit of 1 MiB"),
    "two_documents": ((mission_text() + "---\n" + mission_text()).encode(), "more than one YAML document"),
    "explicit_tag": ((mission_text() + "x: !!binary aGVsbG8=\n").encode(), "YAML tags are not allowed"),
    "bad_timestamp": ((mission_text() + "x: 2001-13-45\n").encode(), "month must be in 1..12"),
    "huge_number": (mission_text(points=f"[[0, 0, -2], [{'9' * 5000}, 0, -2]]").encode(), "a number of 5,000"),
    "huge_string": (mission_text().replace("name: test", "name: " + "x" * 300_000).encode(), "a value of 300,000"),
    "huge_description": ((mission_text() + f"description: {'y' * 5000}\n").encode(), "at most 1,000 characters"),
    "reference_1e7_m": (mission_text(points="[[0, 0, -2], [1.0e+7, 0, -2]]").encode(), "expected a number <= 10000"),
    "reference_1e300_m": (mission_text(points="[[0, 0, -2], [1.0e+300, 0, -2]]").encode(), "<= 10000"),
    "reference_too_long": (
        mission_text(points="[[0, 0, -2], [9000, 0, -2], [-9000, 0, -2], [9000, 0, -2]]", kind="spline").encode(),
        "at most 2000 m",
    ),
    "reference_longer_than_its_timeout": (
        mission_text(points="[[0, 0, -2], [500, 0, -2]]").encode(),  # 120 s at 1.5 m/s is 180 m
        "more than the vehicle can fly in timeout_s (120 s)",
    ),
    "reference_too_many_points": (
        mission_text(points="[" + ", ".join(f"[{i * 0.01:.2f}, 0, -2]" for i in range(10_001)) + "]").encode(),
        "at most 10000 items",
    ),
    "nan": (mission_text(points="[[0, 0, -2], [.nan, 0, -2]]").encode(), "expected a finite number, got nan"),
    "infinity": ((mission_text() + "vehicle: {max_speed_mps: .inf}\n").encode(), "expected a finite number"),
    "timeout_absurd": (mission_text().replace("timeout_s: 120", "timeout_s: 1.0e+30").encode(), "<= 86400"),
    "too_many_obstacles": (
        mission_text("[" + ", ".join(["{kind: box, center: [5, 3, -2], size: [1, 1, 1]}"] * 1001) + "]").encode(),
        "at most 1000 items",
    ),
    "too_many_triangles": (
        mission_text("[" + ", ".join(["{kind: sphere, center: [5, 3, -2], radius_m: 0.2}"] * 300) + "]").encode(),
        "triangles",
    ),
    "many_problems": (
        mission_text("[" + ", ".join(["{kind: sphere, center: [5, 3, -2], radius_m: -1}"] * 500) + "]").encode(),
        "more problems",
    ),
    "long_unknown_key": ((mission_text() + "k" * 900 + ": 1\n").encode(), "unknown key 'kkkk"),
}


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_bytes(data)
    return path


def _huge_mesh_mission(tmp_path: Path) -> Path:
    mesh = tmp_path / "huge.stl"
    with open(mesh, "wb") as f:  # sparse: 100 MiB that take no disk and must never be read
        f.truncate(100 << 20)
    return _write(tmp_path, "huge_mesh", mission_text("[{kind: mesh, file: huge.stl, center: [5, 3, -2]}]").encode())


def _fifo(tmp_path: Path) -> Path:
    path = tmp_path / "fifo.yaml"
    os.mkfifo(path)  # nobody writes it: opening it for reading the ordinary way would block forever
    return path


# name -> (a function of tmp_path giving the path, words of the message)
HOSTILE_PATHS = {
    "dev_zero": (lambda tmp: Path("/dev/zero"), "not a regular file"),
    "fifo": (_fifo, "is a FIFO, not a regular file"),
    "folder": (lambda tmp: tmp, "is a folder, not a regular file"),
    "sparse_1_gib": (lambda tmp: _sparse(tmp / "big.yaml", 1 << 30), "larger than the limit of 1 MiB"),
    "huge_mesh_file": (_huge_mesh_mission, "at most 67,108,864"),
}


def _sparse(path: Path, size: int) -> Path:
    with open(path, "wb") as f:
        f.truncate(size)
    return path


def assert_one_bounded_line(text: str, limit: int = MESSAGE_LIMIT) -> None:
    assert "Traceback" not in text, text[:2000]
    assert len(text.splitlines()) == 1, text[:2000]
    assert len(text) <= limit, f"{len(text)} characters: {text[:400]}..."
    assert not re.search("[\x00-\x08\x0b-\x1f\x7f-\x9f]", text), text[:400]


# ---------------------------------------------------------------------------------------------------
# At the function level


# Large files refused by the schema, well within the YAML caps: tracemalloc would make them slow (seconds).
UNTRACED = {"reference_too_many_points", "too_many_obstacles", "too_many_triangles", "many_problems"}
HOSTILE_TEXTS = [name for name in HOSTILE if name != "not_utf8"]  # only a file can hold bytes that are not UTF-8


@pytest.mark.parametrize("name", HOSTILE_TEXTS)
def test_hostile_text_is_refused_by_parse_mission(name):
    data, words = HOSTILE[name]
    text = data.decode("utf-8")
    traced = name not in UNTRACED
    if traced:
        tracemalloc.start()
    try:
        with pytest.raises(MissionError) as info:
            parse_mission(text, source="hostile.yaml", base_dir=REPO)
        peak = tracemalloc.get_traced_memory()[1] if traced else 0
    finally:
        tracemalloc.stop()
    message = str(info.value)
    assert_one_bounded_line(message)
    assert words in message
    assert message.startswith("hostile.yaml:")
    assert peak < 64 << 20, f"{peak / 1e6:.0f} MB to refuse it"


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_file_is_refused_by_load_mission(name, tmp_path):
    data, words = HOSTILE[name]
    path = _write(tmp_path, name, data)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert_one_bounded_line(str(info.value))
    assert words in str(info.value)
    assert str(info.value).startswith(str(path))


@pytest.mark.parametrize("name", list(HOSTILE_PATHS))
def test_hostile_path_is_refused_by_load_mission(name, tmp_path):
    make, words = HOSTILE_PATHS[name]
    with pytest.raises(MissionError) as info:
        load_mission(make(tmp_path))
    assert_one_bounded_line(str(info.value))
    assert words in str(info.value)


def test_a_big_file_is_read_no_further_than_the_cap_plus_one_byte(tmp_path, monkeypatch):
    path = _sparse(tmp_path / "big.yaml", 1 << 30)
    read = []
    real_read = os.read
    monkeypatch.setattr(safe_yaml.os, "read", lambda fd, n: read.append(n) or real_read(fd, n))
    with pytest.raises(MissionError, match="larger than the limit"):
        load_mission(path)
    assert sum(read) <= safe_yaml.MAX_FILE_BYTES + 1


def test_a_file_of_exactly_the_cap_is_read(tmp_path):
    text = mission_text()
    text += "#" * (safe_yaml.MAX_FILE_BYTES - len(text) - 1) + "\n"
    assert len(text.encode()) == safe_yaml.MAX_FILE_BYTES
    assert load_mission(_write(tmp_path, "at_cap", text.encode())).name == "test"


def test_the_alias_bomb_is_refused_while_composing_before_anything_is_built(monkeypatch):
    built = []
    real = safe_yaml.construct
    monkeypatch.setattr(safe_yaml, "construct", lambda node: built.append(node) or real(node))
    with pytest.raises(MissionError, match="more than 100,000 YAML nodes"):
        parse_mission(BILLION_LAUGHS)
    assert built == []


def test_nested_aliases_within_the_caps_still_load():
    text = mission_text().replace("start: [0, 0, -2]", "start: &p [0, 0, -2]") + "sensor: &s {rate_hz: 10}\n"
    text = text.replace("points: [[0, 0, -2],", "points: [*p,")
    mission = parse_mission(text)
    assert mission.reference.points[0] == mission.start == [0.0, 0.0, -2.0]


def test_control_characters_are_reported_with_line_and_column():
    with pytest.raises(MissionError) as info:
        parse_mission("name: test\nframe: NED\n# ok\n  x\x07\n", source="m.yaml")
    assert str(info.value).startswith("m.yaml:4:4: control character '\\x07' (U+0007)")
    problem = info.value.problems[0]
    assert (problem.line, problem.column) == (4, 4)


@pytest.mark.parametrize("char", ["\t", "\r"])
def test_tab_and_cr_are_allowed(char):
    text = mission_text().replace("\n", f"{char}\n") if char == "\r" else mission_text() + f"#{char}tab\n"
    assert parse_mission(text).name == "test"


def test_every_message_part_is_escaped_and_bounded():
    error = MissionError("a\nb\x1b.yaml" + "/d" * 500, [mission_module.Problem("f\x00", "m\u2028" * 1000, 3, 4)] * 9)
    assert_one_bounded_line(str(error))
    assert "a\\nb\\x1b.yaml" in str(error) and "and " in str(error)
    assert safe_yaml.one_line("x" * 10_000) == "x" * 297 + "..."
    assert safe_yaml.short_repr("y" * 10_000).count("y") < 80


def test_one_problem_keeps_its_message_and_several_are_joined_on_one_line():
    with pytest.raises(MissionError) as info:
        parse_mission(mission_text().replace("timeout_s: 120", "timeout_s: -1") + "sensor: {dropout: 2}\n", "m.yaml")
    text = str(info.value)
    assert_one_bounded_line(text)
    assert len(info.value.problems) == 2
    assert text == " | ".join(f"m.yaml:{p.line}: {p.field}: {p.message}" for p in info.value.problems)


def test_limits_at_their_edge_load():
    edge = (
        mission_text(points="[[0, 0, -2], [1000, 0, -2], [0.001, 0, -2]]")  # 1,999.999 m of reference
        .replace("start: [0, 0, -2]", "start: [-10000, 10000, -2]")
        .replace("timeout_s: 120", "timeout_s: 86400")
    )
    m = parse_mission(edge)
    assert m.start == [-10000.0, 10000.0, -2.0] and m.timeout_s == 86400.0
    with pytest.raises(MissionError, match=r"start\[0\]: expected a number >= -10000, got -10000.01"):
        parse_mission(edge.replace("start: [-10000,", "start: [-10000.01,"))
    with pytest.raises(MissionError, match="the reference is 2000 m long"):
        parse_mission(edge.replace("[0.001, 0, -2]", "[-0.001, 0, -2]"))


def test_a_huge_reference_is_refused_before_reference_construction(monkeypatch):
    from policies import reference

    monkeypatch.setattr(reference.Reference, "__init__", lambda *a, **k: pytest.fail("sampled"))
    with pytest.raises(MissionError, match="at most 2000 m"):
        parse_mission(mission_text(points="[[0, 0, -2], [9000, 0, -2], [-9000, 0, -2]]", kind="spline"))


# ---------------------------------------------------------------------------------------------------
# Through the real command lines


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        list(args), cwd=REPO, capture_output=True, text=True, errors="replace", timeout=SUBPROCESS_TIMEOUT_S
    )


def assert_refused(result: subprocess.CompletedProcess, words: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stdout[-2000:], result.stderr[-2000:])
    err = result.stderr.rstrip("\n")
    assert_one_bounded_line(err, STDERR_LIMIT)
    assert words in err
    assert "Traceback" not in result.stdout


# One of each kind through the command line (each costs a process start); all of them at the function level.
CLI_CASES = [
    "alias_bomb",
    "too_many_aliases",
    "alias_cycle",
    "deep_flow_nesting",
    "list_as_key",
    "mapping_as_key",
    "duplicate_key",
    "nul_in_comment",
    "bel_in_value",
    "c1_nel",
    "not_utf8",
    "too_big",
    "two_documents",
    "huge_number",
    "huge_string",
    "reference_1e7_m",
    "reference_too_long",
    "nan",
    "too_many_obstacles",
    "too_many_triangles",
    "many_problems",
]


@pytest.mark.parametrize("name", CLI_CASES)
def test_dualtrack_check_exits_2_with_one_line(name, tmp_path):
    data, words = HOSTILE[name]
    path = _write(tmp_path, name, data)
    result = run(str(DUALTRACK), "check", str(path))
    assert_refused(result, words)
    assert result.stderr.startswith("error: invalid mission: " + str(path))


@pytest.mark.parametrize("name", list(HOSTILE_PATHS))
def test_dualtrack_check_exits_2_on_hostile_paths(name, tmp_path):
    make, words = HOSTILE_PATHS[name]
    assert_refused(run(str(DUALTRACK), "check", str(make(tmp_path))), words)


@pytest.mark.parametrize("name", ["alias_bomb", "nul_in_comment", "reference_1e7_m", "deep_flow_nesting"])
def test_flight_process_exits_2_on_hostile_missions(name, tmp_path):
    data, words = HOSTILE[name]
    path = _write(tmp_path, name, data)
    result = run(sys.executable, "-m", "flight", "--mission", str(path), "--insecure-cloud", "--log", str(tmp_path))
    assert_refused(result, words)
    assert "flight: error: invalid mission: " in result.stderr


CONFIGS = {
    "alias_bomb": (BILLION_LAUGHS.encode(), "more than 100,000 YAML nodes"),
    "deep_nesting": (("limits: " + _nest(5000) + "\n").encode(), "nested more than 32 levels"),
    "list_as_key": (b"[1, 2]: 3\n", "cannot be a mapping key"),
    "bel_in_comment": (b"connect_timeout_s: 5  # \x07\n", "U+0007"),
    "nul": (b"mission: a\x00b\n", "U+0000"),
    "not_utf8": (b"mission: \xff\n", "not UTF-8"),
    "too_big": (b"#" + b"x" * (1 << 20) + b"\n", "larger than the limit of 1 MiB"),
    "duplicate_key": (b"connect_timeout_s: 5\nconnect_timeout_s: 6\n", "duplicate key"),
    "long_unknown_key": (b"k" * 900 + b": 1\n", "Extra inputs are not permitted"),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_flight_process_exits_2_on_hostile_config_files(name, tmp_path):
    data, words = CONFIGS[name]
    path = _write(tmp_path, name, data)
    result = run(sys.executable, "-m", "flight", "--config", str(path), "--insecure-cloud", "--log", str(tmp_path))
    assert_refused(result, words)
    assert result.stderr.startswith("flight: error: " + str(path))


def test_flight_process_exits_2_on_a_fifo_config(tmp_path):
    result = run(sys.executable, "-m", "flight", "--config", str(_fifo(tmp_path)), "--insecure-cloud")
    assert_refused(result, "is a FIFO")


def test_safe_yaml_loads_a_config_within_the_caps(tmp_path):
    path = _write(tmp_path, "ok", b"a: &x {b: [1, 2.5, null]}\nc: *x\n")
    assert safe_yaml.load_file(path) == {"a": {"b": [1, 2.5, None]}, "c": {"b": [1, 2.5, None]}}
    assert safe_yaml.load_file(_write(tmp_path, "empty", b"# nothing\n")) is None


# ---------------------------------------------------------------------------------------------------
# Fuzzing: the loader raises MissionError (one bounded line) or returns a Mission, within bounds


FUZZ_PEAK_BYTES = 64 << 20
FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=2000,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
TOKENS = [
    "&a ",
    "&b ",
    "*a",
    "*b",
    "[",
    "]",
    "{",
    "}",
    ", ",
    ": ",
    "? ",
    "- ",
    "\n",
    "\n  ",
    "\n    ",
    "#",
    "'",
    '"',
    "---\n",
    "...\n",
    "<<: ",
    "!!str ",
    "!x ",
    "|\n",
    ">\n",
    "\x00",
    "\x07",
    "\x1b",
    "\x7f",
    "\x85",
    "\u2028",
    "\ufeff",
    "\t",
    "\r",
    "1e400",
    "1.0e+7",
    "-1.0e+308",
    ".nan",
    ".inf",
    "9" * 120,
    "0x" + "f" * 30,
    "2001-13-45",
    "1:2:3",
    "null",
    "~",
    "true",
    "name",
    "frame",
    "NED",
    "start",
    "reference",
    "points",
    "kind",
    "spline",
    "polyline",
    "speed_mps",
    "timeout_s",
    "goal_radius_m",
    "obstacles",
    "sphere",
    "box",
    "mesh",
    "radius_m",
    "size",
    "center",
    "file",
    "x.obj",
    "vehicle",
    "max_speed_mps",
    "[0, 0, -2]",
    "[1, 0, -2]",
    "é",
    "\U0001f600",
]
SHIPPED_TEXTS = [p.read_text(encoding="utf-8") for p in SHIPPED_MISSIONS]
_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="dualtrack-fuzz-"))


def check_loader_property(text: str | None = None, data: bytes | None = None) -> None:
    """parse_mission (or load_mission, for bytes) returns a Mission or raises a bounded one-line
    MissionError; nothing else, within FUZZ_PEAK_BYTES of Python memory."""
    tracemalloc.start()
    try:
        try:
            if data is not None:
                path = _FUZZ_DIR / "fuzz.yaml"
                path.write_bytes(data)
                result = load_mission(path)
            else:
                result = parse_mission(text, source="fuzz.yaml", base_dir=MISSIONS_DIR)
        except MissionError as exc:
            assert_one_bounded_line(str(exc))
        else:
            assert isinstance(result, Mission)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < FUZZ_PEAK_BYTES, f"{peak / 1e6:.0f} MB"


@FUZZ
@given(st.binary(max_size=2000))
def test_fuzz_random_bytes(data):
    check_loader_property(data=data)


@FUZZ
@given(st.lists(st.sampled_from(TOKENS), max_size=120).map("".join))
def test_fuzz_yaml_like_tokens(text):
    check_loader_property(text)


@FUZZ
@given(
    st.lists(st.sampled_from(TOKENS), max_size=40).map("".join),
    st.lists(st.sampled_from(TOKENS), max_size=40).map("".join),
)
def test_fuzz_tokens_inside_a_valid_mission(head, tail):
    check_loader_property(head + mission_text() + tail)
    check_loader_property(mission_text().replace("timeout_s: 120", "timeout_s: " + tail[:40]))


def _mutate(text: str, rng: random.Random, n: int) -> str:
    for _ in range(n):
        op = rng.randrange(5)
        i = rng.randrange(len(text) + 1)
        j = min(len(text), i + rng.randrange(1, 40))
        if op == 0:  # insert a token
            text = text[:i] + rng.choice(TOKENS) + text[i:]
        elif op == 1:  # delete a slice
            text = text[:i] + text[j:]
        elif op == 2:  # duplicate a slice
            text = text[:j] + text[i:j] + text[j:]
        elif op == 3:  # a number made absurd
            text = re.sub(r"-?\d+\.\d+", rng.choice(["1.0e+9", "-9.9e+307", ".nan", "0.0", "1" * 99]), text, count=1)
        else:  # one character flipped
            if text:
                text = text[: i - 1] + chr(rng.randrange(0, 0x3000)) + text[i:] if i else text
    return text


@FUZZ
@given(st.sampled_from(range(len(SHIPPED_TEXTS))), st.integers(0, 2**32 - 1), st.integers(1, 8))
def test_fuzz_mutations_of_the_shipped_missions(index, seed, n):
    check_loader_property(_mutate(SHIPPED_TEXTS[index], random.Random(seed), n))


def test_every_shipped_mission_still_loads_and_flies_the_same_limits():
    for path in SHIPPED_MISSIONS:
        mission = load_mission(path)
        assert mission.name == path.stem
        check_loader_property(path.read_text(encoding="utf-8"))


@pytest.mark.parametrize(
    "spec, message",
    [
        ("forest:length=1e6", "<= 500"),
        ("forest:length=500,density=50,width=20", "at most 5,000 m^2"),
        ("forest:length=200,density=50,width=20", "at most 1,000"),
        ("forest:length=500,width=100,density=0.1", "<= 20"),  # the red team's: a 20M-cell grid
        ("mixed:length=500,width=100,lateral=100,density=0.25,waypoints=50", "<= 20"),
        ("mixed:length=500,width=20,lateral=20,density=0.25,waypoints=50", "at most 5,000 m^2"),
        ("mixed:length=240,width=20,lateral=20,density=0.25,waypoints=50", "the drawn path's length"),
        ("mixed:waypoints=100000", "<= 50"),
        ("forest:seed=99999999999999", "<= 4.29497e+09"),
    ],
)
def test_generator_specs_are_bounded_and_refused_in_one_line(spec, message):
    """A `--generate` spec is input like a file: no value makes the generator run or allocate without bound."""
    from sitl.harness.bench import BenchInputError, generated_missions

    with pytest.raises(BenchInputError, match=re.escape(message)) as info:
        generated_missions(spec)
    assert "\n" not in str(info.value) and len(str(info.value)) <= 500


@pytest.mark.parametrize(
    "spec",
    [
        "forest:length=250,width=20,density=0.1",
        "forest:length=500,width=10,density=0.2",
        "mixed:length=100,width=20,lateral=20,density=0.25,waypoints=10",
    ],
)
def test_generator_specs_at_the_bounds_draw_within_seconds(spec):
    """At the bounds one draw takes about a second (the gap check's grid: 2M cells of 5 cm)."""
    import time

    from sitl.harness.generate import generate_mission

    t0 = time.perf_counter()
    mission = generate_mission(spec)
    assert mission.obstacles and time.perf_counter() - t0 < 20.0  # generous: two shared cores


# ---------------------------------------------------------------------------------------------------
# Mesh headers: Open3D sizes its arrays from a PLY's (or STL's) counts, so they are checked first

MESH_PROBE_LIMIT_BYTES = 2 << 30  # RLIMIT_AS of the probe: the 2e8-vertex PLY made Open3D take 4.7 GB


def _ply(count: int, fmt: str = "binary_little_endian") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\ncomment 238 bytes or so\nelement vertex {count}\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()


MESH_HEADERS = {
    "ply_2e8_vertices": ("v.ply", _ply(200_000_000), "says it has 200,000,000 vertex, 1 face"),
    "ply_2e9_vertices": ("v.ply", _ply(2_000_000_000), "says it has 2,000,000,000 vertex"),
    "ply_ascii_2e9": ("v.ply", _ply(2_000_000_000, "ascii"), "2 a value as text"),
    "ply_big_endian": ("v.ply", _ply(10**12, "binary_big_endian"), "1,000,000,000,000 vertex"),
    "ply_no_end_header": ("v.ply", b"ply\nformat ascii 1.0\nelement vertex 2000000000\n", "no end_header"),
    "ply_unknown_type": ("v.ply", _ply(3).replace(b"float x", b"float128 x"), "not a usable PLY"),
    "stl_count_beyond_the_file": ("v.stl", bytes(80) + (400_000_000).to_bytes(4, "little") + bytes(50), "bytes hold 1"),
}


@pytest.mark.parametrize("name", list(MESH_HEADERS))
def test_a_mesh_header_that_announces_more_than_the_file_holds_is_refused_cheaply(name, tmp_path):
    """In a process that cannot map 2 GiB: refused with MissionError in well under a second, never a
    MemoryError or a kill."""
    file, data, words = MESH_HEADERS[name]
    (tmp_path / file).write_bytes(data)
    mission = _write(tmp_path, "m", mission_text(f"[{{kind: mesh, file: {file}, center: [5, 3, -2]}}]").encode())
    probe = (
        "import resource, sys, time\n"
        f"resource.setrlimit(resource.RLIMIT_AS, ({MESH_PROBE_LIMIT_BYTES}, {MESH_PROBE_LIMIT_BYTES}))\n"
        "from flight.mission import MissionError, load_mission\n"
        "t0 = time.perf_counter()\n"
        "try:\n"
        "    load_mission(sys.argv[1])\n"
        "except MissionError as exc:\n"
        "    print(f'{time.perf_counter() - t0:.3f}', exc)\n"
        "    raise SystemExit(3)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe, str(mission)], capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert result.returncode == 3, result.stderr[-2000:]
    seconds, message = result.stdout.strip().split(" ", 1)
    assert words in message and float(seconds) < 0.5, result.stdout
    assert_one_bounded_line(message)


def test_meshes_whose_headers_fit_still_load(tmp_path):
    box = o3d.geometry.TriangleMesh.create_box()
    box.compute_triangle_normals()
    for file, ascii_ in [("b.ply", True), ("c.ply", False), ("d.stl", False), ("e.obj", True)]:
        o3d.io.write_triangle_mesh(str(tmp_path / file), box, write_ascii=ascii_)
        assert mission_module.check_mesh_file(tmp_path / file)[1] == 12
    text = (
        b"solid x\n" + b"facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\n"
    )
    (tmp_path / "f.stl").write_bytes(text + b"endsolid x\n")  # ASCII STL: no count to check
    assert mission_module.check_mesh_file(tmp_path / "f.stl")[1] == 1


def test_mesh_triangles_must_name_vertices_the_file_has(tmp_path):
    (tmp_path / "t.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    with pytest.raises(ValueError, match="vertex indices beyond its 3 vertices"):
        mission_module.check_mesh_file(tmp_path / "t.ply")


def test_a_config_the_group_or_others_can_write_is_refused(tmp_path):
    path = _write(tmp_path, "companion", b"connect_timeout_s: 5\n")
    os.chmod(path, 0o664)
    result = run(sys.executable, "-m", "flight", "--config", str(path), "--insecure-cloud", "--log", str(tmp_path))
    assert_refused(result, "chmod go-w")
    assert result.stderr.startswith("flight: error: " + str(path))


def test_an_obj_with_more_faces_than_the_triangle_cap_is_refused_before_open3d(tmp_path, monkeypatch):
    monkeypatch.setattr(mission_module, "MAX_WORLD_TRIANGLES", 10)
    (tmp_path / "f.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f 1 2 3\n" * 11)
    monkeypatch.setattr(o3d.io, "read_triangle_mesh", lambda *a: pytest.fail("Open3D was called"))
    with pytest.raises(ValueError, match="has 11 faces; at most 10 triangles"):
        mission_module.check_mesh_file(tmp_path / "f.obj")
