"""Malformed config and geometry files: broken YAML, and valid YAML with the wrong content (wrong types, NaN/inf,
huge numbers, wrong leg counts, unknown keys, duplicate channel maps, broadcast/multicast hosts).

Properties: loading raises a ValueError (pydantic's ValidationError is one) that names the file or the field,
never another exception; every validation error points at a field that was actually broken; and whatever
validates is usable: only finite numbers, unicast hosts, a channel map with six distinct (node, channel) pairs,
a board client that either constructs or refuses with BoardConfigError.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from stringpose.config import DESIGNED_GEOMETRY_FILE, GeometryFile, Settings, load_geometry, load_settings, load_yaml
from stringpose.fpga.client import BoardClient, BoardConfigError

FUZZ = settings(derandomize=True, max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

DEFAULT = Settings().model_dump(mode="json")
GEOMETRY = load_yaml(DESIGNED_GEOMETRY_FILE)
HOSTS = ("224.0.0.1", "239.255.255.250", "255.255.255.255", "ff02::1", "::ffff:224.0.0.251", "", " ", "a b",
         "127.0.0.1", "localhost", "0.0.0.0")


# ---------------------------------------------------------------- helpers
def _paths(tree, prefix=()) -> list[tuple]:
    """Every path into a JSON-like tree (dict keys and list indices), containers included."""
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _paths(v, (*prefix, i))
    return out


def _get(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def _finite_everywhere(tree) -> bool:
    if isinstance(tree, float):
        return math.isfinite(tree)
    if isinstance(tree, dict):
        return all(_finite_everywhere(v) for v in tree.values())
    if isinstance(tree, list | tuple):
        return all(_finite_everywhere(v) for v in tree)
    return True


values = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 70), st.integers(-(1 << 80), 1 << 80),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from((1e308, -1e308, 1e-320, float("nan"))),
    st.text(max_size=12), st.sampled_from(HOSTS),
    st.lists(st.integers(-2, 70), max_size=8), st.lists(st.floats(allow_nan=True), max_size=8),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2), st.just([[[[[1]]]]]),
)
# (path index, action, value): replace the node at a path, drop it, add an unknown key, append/drop a list item
edit = st.tuples(st.integers(0, 10_000), st.sampled_from(("replace", "replace", "replace", "delete", "unknown",
                                                          "append", "pop", "poison")), values)
POISON = (float("nan"), float("inf"), -float("inf"), 1e308, -(10**400), 10**30)


def _apply(tree: dict, edits: list[tuple]) -> tuple[dict, list[tuple]]:
    """Apply the edits to a deep copy -> (tree, the paths that were touched)."""
    t = copy.deepcopy(tree)
    touched = []
    for i, action, v in edits:
        v = copy.deepcopy(v)  # st.just() hands out one shared object
        paths = _paths(t)
        if action == "poison":  # a number leaf becomes NaN, infinite or huge
            paths = [p for p in paths if isinstance(_get(t, p), int | float) and not isinstance(_get(t, p), bool)]
            action, v = "replace", POISON[(i >> 8) % len(POISON)]
        path = paths[i % len(paths)]
        if not path:
            if action == "unknown":
                t["no_such_section"] = v
                touched.append(("no_such_section",))
            continue
        parent = _get(t, path[:-1])
        key = path[-1]
        node = parent[key]
        if action == "replace":
            parent[key] = v
        elif action == "delete":
            if isinstance(parent, dict):
                del parent[key]
            else:  # a list one shorter: the list is what changed
                parent.pop(key)
                path = path[:-1]
        elif action == "unknown" and isinstance(node, dict):
            node["no_such_key"] = v
            path = (*path, "no_such_key")
        elif action == "append" and isinstance(node, list):
            node.append(v if v is not None else (node[-1] if node else 0))
        elif action == "pop" and isinstance(node, list) and node:
            node.pop()
        else:
            continue
        touched.append(path)
    return t, touched


def _related(loc: tuple, touched: list[tuple]) -> bool:
    """The error's location is a touched path, inside one, or contains one (a container that was edited)."""
    loc = tuple(str(x) for x in loc if x != "[key]")
    for p in touched:
        p = tuple(str(x) for x in p)
        k = min(len(loc), len(p))
        if loc[:k] == p[:k]:
            return True
    return False


def _check_errors(exc: ValidationError, touched: list[tuple], model_messages: tuple[str, ...]) -> None:
    text = str(exc)
    for err in exc.errors():
        loc = tuple(err["loc"])
        if loc:
            assert ".".join(str(x) for x in loc) in text  # the message names the field
            assert _related(loc, touched), (loc, touched, text)
        else:  # a model-level check: its message must say which fields
            assert any(m in err["msg"] for m in model_messages), err["msg"]


def _unicast(host: str) -> bool:
    import ipaddress

    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return bool(host) and not any(c.isspace() for c in host)
    ip = getattr(ip, "ipv4_mapped", None) or ip
    return not (ip.is_multicast or str(ip) == "255.255.255.255")


# ---------------------------------------------------------------- generated content
@FUZZ
@given(edits=st.lists(edit, min_size=1, max_size=4))
def test_settings_content_fuzz(edits):
    data, touched = _apply(DEFAULT, edits)
    try:
        s = Settings.model_validate(data)
    except ValidationError as exc:
        event("refused")
        _check_errors(exc, touched, ("board channel map",))
        return
    event("accepted")
    dumped = s.model_dump(mode="json")
    assert _finite_everywhere(dumped)
    for host in (s.board.host, s.emulator.host, s.api.host, *(s.board.addresses or {}).values()):
        assert _unicast(host.rsplit(":", 1)[0] if host.count(":") == 1 else host), host
    nodes = s.board.nodes or (s.board.node,) * 6
    assert len(set(zip(nodes, s.board.channels, strict=True))) == 6
    assert 0 < s.board.timeout_ms <= 10_000
    try:
        BoardClient.from_config(s.board)
    except BoardConfigError as exc:  # a map the client cannot serve: refused, with what to change
        assert "board" in str(exc)


@FUZZ
@given(edits=st.lists(edit, min_size=1, max_size=3))
def test_geometry_content_fuzz(edits, tmp_path):
    data, touched = _apply(GEOMETRY, edits)
    try:
        g = GeometryFile.model_validate(data).to_geometry()
    except ValidationError as exc:
        event("refused")
        _check_errors(exc, touched, ())
        return
    event("accepted")
    import numpy as np

    assert g.params.shape == (6, 7) and np.all(np.isfinite(g.params))
    p = tmp_path / "g.yaml"
    p.write_text(yaml.safe_dump(data))
    assert np.array_equal(load_geometry(p).params, g.params)


def _load_any(path: Path):
    """load_settings, and load_geometry on the same file: each returns or raises ValueError naming the problem."""
    outcomes = []
    for fn in (load_settings, load_geometry):
        try:
            fn(path)
            outcomes.append("ok")
        except ValidationError as exc:
            assert exc.errors()
            outcomes.append("invalid")
        except ValueError as exc:
            assert str(path) in str(exc), exc  # a file-level problem names the file
            outcomes.append("bad file")
    return outcomes


YAML_TEXT = yaml.safe_dump(DEFAULT, sort_keys=False) + "\n" + yaml.safe_dump(GEOMETRY, sort_keys=False)
YAML_CHARS = ":-[]{}&*!|>'\"#%@`,? \t\n\\0123456789.eE+xn"
char_edit = st.tuples(st.integers(0, 1 << 16), st.sampled_from(("insert", "delete", "replace")),
                      st.sampled_from(YAML_CHARS), st.integers(1, 4))


@settings(FUZZ, max_examples=100)
@given(edits=st.lists(char_edit, min_size=1, max_size=6))
def test_mutated_yaml_text(edits, tmp_path):
    text = YAML_TEXT
    for pos, action, ch, n in edits:
        i = pos % (len(text) + 1)
        if action == "insert":
            text = text[:i] + ch * n + text[i:]
        elif action == "delete":
            text = text[:i] + text[i + n:]
        else:
            text = text[:i] + ch * n + text[i + n:]
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    for o in _load_any(p):
        event(o)


@FUZZ
@given(raw=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_random_bytes_as_a_config_file(raw, tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_bytes(raw)
    _load_any(p)


# ---------------------------------------------------------------- named cases
def _alias_bomb(levels: int, width: int) -> str:
    lines = ["a0: &a0 [" + ", ".join(["1"] * width) + "]"]
    for k in range(1, levels):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * width) + "]")
    return "\n".join(lines) + f"\nboard: {{channels: *a{levels - 1}}}\n"


NASTY_FILES = {
    "deep list": "board: " + "[" * 800 + "]" * 800,
    "deep map": "{a: " * 800 + "1" + "}" * 800,
    "not utf-8": b"\xff\xfe\x00b\x00o\x00a\x00r\x00d\x00",
    "nul byte": b"board:\x00 {}",
    "tab indent": "board:\n\thost: x",
    "unclosed": "board: {port: 5",
    "python tag": "board: !!python/object/apply:os.system [true]",
    "huge int literal": "board:\n  port: 1" + "0" * 5000,
    "alias bomb": _alias_bomb(levels=8, width=9),  # 9^8 = 43 million values from 300 bytes
    "list at top": "- board\n- api",
    "scalar at top": "just text",
}


@pytest.mark.parametrize("name", list(NASTY_FILES))
def test_nasty_files_are_refused_by_name(name, tmp_path):
    raw = NASTY_FILES[name]
    p = tmp_path / "cfg.yaml"
    p.write_bytes(raw if isinstance(raw, bytes) else raw.encode())
    with pytest.raises(ValueError) as info:
        load_settings(p)
    assert str(p) in str(info.value) or isinstance(info.value, ValidationError), info.value


def test_alias_bomb_is_refused_before_validation(tmp_path):
    """Regression: 9^8 values from 1 kB of YAML aliases validated in microseconds, but formatting the
    ValidationError (printing it, logging it) took seconds; a level more, minutes. load_yaml now counts."""
    p = tmp_path / "cfg.yaml"
    p.write_text(NASTY_FILES["alias bomb"])
    with pytest.raises(ValueError, match="aliases") as info:
        load_settings(p)
    assert not isinstance(info.value, ValidationError) and str(p) in str(info.value)
    p.write_text("board: {channels: &ch [6, 5, 4, 3, 2, 1]}\nrig: {encoder: {first_index_mm: *ch}}\n")
    s = load_settings(p)  # an alias used modestly still loads
    assert s.board.channels == (6, 5, 4, 3, 2, 1) and s.rig.encoder.first_index_mm == (6.0, 5.0, 4.0, 3.0, 2.0, 1.0)


def test_empty_file_is_the_defaults(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("# nothing\n")
    assert load_settings(p) == Settings()


SETTINGS_CASES = [
    ({"board": {"timeout_ms": float("inf")}}, "board.timeout_ms"),
    ({"board": {"timeout_ms": 1e300}}, "board.timeout_ms"),
    ({"board": {"timeout_ms": float("nan")}}, "board.timeout_ms"),
    ({"board": {"port": 10**30}}, "board.port"),
    ({"board": {"port": "1394x"}}, "board.port"),
    ({"board": {"host": "224.0.0.1"}}, "board.host"),
    ({"board": {"host": "255.255.255.255"}}, "board.host"),
    ({"board": {"host": "::ffff:239.1.2.3"}}, "board.host"),
    ({"board": {"addresses": {1: "239.1.2.3:1394"}}}, "board.addresses"),
    ({"emulator": {"host": "224.0.0.1"}}, "emulator.host"),
    ({"api": {"host": "255.255.255.255"}}, "api.host"),
    ({"board": {"channels": [1, 2, 3, 4, 5]}}, "board.channels"),
    ({"board": {"channels": [1, 2, 3, 4, 5, 6, 7]}}, "board.channels"),
    ({"board": {"channels": [1, 1, 2, 3, 4, 5]}}, "board channel map"),
    ({"board": {"nodes": [0, 0, 0, 1, 1, 1], "channels": [1, 2, 3, 1, 2, 2]}}, "board channel map"),
    ({"board": {"directions": [1, 1, 1, 1, 1, 1.5]}}, "board.directions.5"),
    ({"board": {"colour": "red"}}, "board.colour"),
    ({"boards": {}}, "boards"),
    ({"rig": {"encoder": {"counts_per_mm": float("nan")}}}, "rig.encoder.counts_per_mm"),
    ({"rig": {"encoder": {"first_index_mm": [12.0, 13.5, 11.25, 14.0, 12.75, float("inf")]}}},
     "rig.encoder.first_index_mm.5"),
    ({"emulator": {"robot_registration_pose": [0, 0, 0, 0, 0, float("nan")]}}, "emulator.robot_registration_pose.5"),
    ({"emulator": {"walk": {"bob_mm": float("inf")}}}, "emulator.walk.bob_mm"),
    ({"emulator": {"noise_mm": float("inf")}}, "emulator.noise_mm"),
    ({"core": {"rate_hz": "fast"}}, "core.rate_hz"),
    ({"api": {"positioner": "ur"}}, "api.ur section"),
]


@pytest.mark.parametrize(("data", "field"), SETTINGS_CASES, ids=[f for _, f in SETTINGS_CASES])
def test_bad_settings_name_the_field(data, field, tmp_path):
    with pytest.raises(ValidationError) as info:
        Settings.model_validate(data)
    assert field in str(info.value)
    p = tmp_path / "cfg.yaml"  # and the same through a file (YAML .inf/.nan included)
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ValidationError) as info:
        load_settings(p)
    assert field in str(info.value)


def _geometry_with(edit_fn):
    g = copy.deepcopy(GEOMETRY)
    edit_fn(g)
    return g


GEOMETRY_CASES = [
    (lambda g: g["legs"].pop(), "legs"),
    (lambda g: g["legs"].extend(g["legs"][:3]), "legs"),  # nine strings: more than the DQLA's eight channels
    (lambda g: g.update(legs=[]), "legs"),
    (lambda g: g["legs"][0].update(B_mm=[1.0, 2.0]), "legs.0.B_mm"),
    (lambda g: g["legs"][1].update(H_mm=[1.0, 2.0, 3.0, 4.0]), "legs.1.H_mm"),
    (lambda g: g["legs"][2]["B_mm"].__setitem__(1, float("nan")), "legs.2.B_mm.1"),
    (lambda g: g["legs"][3].update(dL_mm=float("inf")), "legs.3.dL_mm"),
    (lambda g: g["legs"][4].update(dL_mm=-float("inf")), "legs.4.dL_mm"),
    (lambda g: g["legs"][5].update(dL_mm="five"), "legs.5.dL_mm"),
    (lambda g: g["legs"][0].update(dL_mm=10**400), "legs.0.dL_mm"),
    (lambda g: g["legs"][0].update(colour="red"), "legs.0.colour"),
    (lambda g: g.update(units="inch"), "units"),
    (lambda g: g.pop("name"), "name"),
    (lambda g: g.update(legs={"a": 1}), "legs"),
]


@pytest.mark.parametrize(("edit_fn", "field"), GEOMETRY_CASES, ids=[f"{i}-{f}" for i, (_, f) in
                                                                     enumerate(GEOMETRY_CASES)])
def test_bad_geometry_names_the_field(edit_fn, field, tmp_path):
    data = _geometry_with(edit_fn)
    with pytest.raises(ValidationError) as info:
        GeometryFile.model_validate(data)
    assert field in str(info.value)
    p = tmp_path / "g.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match=field.split(".")[0]):
        load_geometry(p)
