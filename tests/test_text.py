"""The compiled message templates write what the straightforward formatting writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonref import fixed

from modpkm_cnc.output.text import LIMIT, Template

finite = st.floats(min_value=-LIMIT / 2, max_value=LIMIT / 2, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(values=st.lists(finite, min_size=1, max_size=40))
def test_fixed_point_numbers(values):
    got = [m.decode() for m in Template("{f0}").fill(np.array(values)[:, None])]
    assert got == [fixed(v) for v in values]
    for text, v in zip(got, values, strict=True):
        assert float(text) == round(v * 1e9) / 1e9  # the shortest decimal of the rounded value
        assert "e" not in text and "." in text and (text.endswith(".0") or not text.endswith("0"))


def test_edges_of_fixed_point():
    values = [0.0, -0.0, 4e-10, -4e-10, 5e-10, 1.5e-9, 0.9999999995, 1.0, -1.0, 123.4567890004,
              -1.23456789e-5, 1e5 + 0.5]
    got = [m.decode() for m in Template("{f0}").fill(np.array(values)[:, None])]
    assert got == ["0.0", "0.0", "0.0", "0.0", "0.0", "0.000000002", "1.0", "1.0", "-1.0", "123.456789",
                   "-0.000012346", "100000.5"]


@settings(max_examples=50, deadline=None)
@given(rows=st.lists(st.tuples(st.integers(-10**15, 10**15), finite, finite), min_size=1, max_size=20))
def test_rows_and_messages(rows):
    """Integers as integers, several messages per row in row order, literal braces untouched."""
    template = Template('{"t": {i0}, "v": [{f1}, {f2}]}\n{"w": {f2}, "n": {i0}}')
    values = np.array(rows, dtype=object).astype(float)
    got = template.fill(values)
    assert len(got) == 2 * len(rows)
    ints = values[:, 0].astype(np.int64).tolist()
    for k, (i, a, b) in enumerate(zip(ints, values[:, 1], values[:, 2], strict=True)):
        assert got[2 * k] == f'{{"t": {i}, "v": [{fixed(a)}, {fixed(b)}]}}'.encode()
        assert got[2 * k + 1] == f'{{"w": {fixed(b)}, "n": {i}}}'.encode()
        assert json.loads(got[2 * k])["v"] == [pytest.approx(a, abs=6e-10), pytest.approx(b, abs=6e-10)]


def test_templates_without_slots():
    assert Template('{"a": 1}\n[]').fill(np.zeros((2, 0))) == [b'{"a": 1}', b"[]"] * 2
    assert Template("{x1} {f} {{f0}}").fill(np.array([[0.25]])) == [b"{x1} {f} {0.25}"]


def test_bad_values_are_refused():
    template = Template("[{f0}, {f1}]")
    assert template.fill(np.zeros((0, 2))) == []
    for bad in (np.nan, np.inf, -np.inf, LIMIT, -2 * LIMIT):
        with pytest.raises(ValueError, match="not finite or not below"):
            template.fill(np.array([[0.0, bad]]))
    with pytest.raises(ValueError, match="expected"):
        template.fill(np.zeros((3, 1)))


def test_a_joint_name_with_braces_stays_a_name():
    """Names are JSON literals inside the template: a name that looks like a slot is escaped."""
    from modpkm_cnc.output.mcap_file import ChunkBuilder
    from modpkm_cnc.output.viewing import ViewingChannels

    builder = ChunkBuilder()
    channels = {topic: k for k, topic in enumerate(("/joint_states", "/tool_pose", "/tf", "/tool_path",
                                                    "/log"), start=1)}
    names = ["{f0}", 'q"}', "a{b}", "é"]
    view = ViewingChannels(builder, names, 1000.0, channels=channels)
    view.write(np.zeros(1), np.ones((1, 4)), np.zeros((1, 4)), np.zeros((1, 4)))
    builder.close()
    (chunk,) = builder.take()
    import zstandard

    data = zstandard.ZstdDecompressor().decompress(chunk.record[chunk.record.index(b"\x28\xb5\x2f\xfd"):])
    text = data[data.index(b'{"timestamp"'):]
    msg = json.loads(text)
    assert [j["name"] for j in msg["joints"]] == names
    assert [j["position"] for j in msg["joints"]] == [0.001] * 4
    for name in names[1:]:  # only a brace that would start a slot is escaped
        assert json.dumps(name).encode() in text
