"""Fault specs: validation messages, spec strings, the live set, the catalogue in the docs."""

from __future__ import annotations

import re

import pytest

from hil.faults.spec import (FAULT_TYPES, FaultError, FaultExists, FaultNotFound, FaultSet,
                             FaultSpec, parse_fault_spec)
from hil_tests.conftest import REPO


def test_defaults_are_filled_in_and_the_name_follows_type_and_stream():
    spec = FaultSpec("latency", "downstream", {"ms": "20"})
    assert spec.name == "latency_downstream"
    assert dict(spec.attributes) == {"ms": 20.0, "jitter_ms": 0.0}
    assert spec.toxicity == 1.0 and spec.start_s == 0.0 and spec.duration_s is None
    assert spec.describe() == ("latency downstream ms=20 jitter_ms=0, toxicity 1, from now "
                               "until removed")
    with pytest.raises(TypeError):
        spec.attributes["ms"] = 3  # frozen


@pytest.mark.parametrize("kwargs, message", [
    (dict(type="latncy"), r"unknown fault type 'latncy'; expected one of: latency, bandwidth"),
    (dict(type="latency", attributes={"ms": 1, "size": 3}),
     r"latency has no attribute 'size'; accepted: ms, jitter_ms"),
    (dict(type="latency", attributes={}), r"latency needs attribute ms \(delay: a number in "
                                          r"\[0, 60000\] ms\)"),
    (dict(type="latency", attributes={"ms": -5}),
     r"latency attribute ms = -5 is out of range: expected a number in \[0, 60000\] ms"),
    (dict(type="latency", attributes={"ms": "soon"}), r"ms = 'soon' is not a number"),
    (dict(type="slicer", attributes={"size": 2.5}), r"size = 2.5 is not an integer"),
    (dict(type="byte_swap", attributes={"word": 3}), r"word = 3 is not accepted: expected one "
                                                     r"of 2, 4, 8"),
    (dict(type="stall", attributes={"close": "maybe"}), r"close = 'maybe' is not a boolean"),
    (dict(type="blackhole", stream="down"), r"stream 'down' is not a stream: expected "
                                            r"'upstream' \(controller -> plant\)"),
    (dict(type="blackhole", toxicity=1.5), r"toxicity = 1.5 is out of range: expected a "
                                           r"probability in \[0, 1\]"),
    (dict(type="blackhole", duration_s=0), r"duration_s = 0 is out of range: expected seconds > 0"),
    (dict(type="blackhole", start_s=-1), r"start_s = -1 is out of range"),
    (dict(type="blackhole", name="no spaces"), r"fault name 'no spaces' is not accepted"),
])
def test_invalid_specs_say_what_is_expected(kwargs, message):
    with pytest.raises(FaultError, match=message):
        FaultSpec(**kwargs)


def test_from_json_rejects_unknown_fields_and_needs_a_type():
    with pytest.raises(FaultError, match=r"no field 'colour'; accepted: name, type, stream"):
        FaultSpec.from_json({"type": "drop", "colour": "red"})
    with pytest.raises(FaultError, match=r"needs a type; expected one of: latency"):
        FaultSpec.from_json({"stream": "upstream"})
    with pytest.raises(FaultError, match=r"must be a JSON object"):
        FaultSpec.from_json([1, 2])
    spec = FaultSpec.from_json({"type": "drop", "stream": "upstream", "toxicity": 0.5,
                                "attributes": {"every": 3}, "duration_s": None})
    assert FaultSpec.from_json(spec.to_json()) == spec


def test_spec_strings_round_trip():
    spec = parse_fault_spec("stall:upstream,ms=100,close=true,start_s=2,duration_s=0.5")
    assert (spec.type, spec.stream, spec.start_s, spec.duration_s) == ("stall", "upstream", 2.0, 0.5)
    assert dict(spec.attributes) == {"ms": 100.0, "close": True}
    assert parse_fault_spec("latency,ms=20").stream == "downstream"
    for s in (spec, FaultSpec("corrupt", attributes={"probability": 1e-3}, toxicity=0.25,
                              name="c1"), FaultSpec("byte_swap", "upstream")):
        assert parse_fault_spec(s.to_text()) == s
    with pytest.raises(FaultError, match=r"'ms' is not key=value"):
        parse_fault_spec("latency:downstream,ms")


def test_update_merges_attributes_and_refuses_the_rest():
    spec = FaultSpec("latency", attributes={"ms": 20, "jitter_ms": 5})
    new = spec.with_changes({"attributes": {"ms": 40}, "toxicity": 0.5})
    assert dict(new.attributes) == {"ms": 40.0, "jitter_ms": 5.0} and new.toxicity == 0.5
    with pytest.raises(FaultError, match=r"cannot change 'stream'; accepted: attributes, "
                                         r"toxicity, duration_s"):
        spec.with_changes({"stream": "upstream"})
    with pytest.raises(FaultError, match=r"ms = -1 is out of range"):
        spec.with_changes({"attributes": {"ms": -1}})


def test_fault_set_keeps_order_names_and_versions():
    fs = FaultSet()
    a = fs.add(FaultSpec("latency", attributes={"ms": 1}), 10.0)
    b = fs.add(FaultSpec("drop", "upstream"), 11.0)
    assert [e.spec.name for e in fs] == ["latency_downstream", "drop_upstream"]
    assert fs.for_stream("upstream") == [b] and a.id != b.id
    with pytest.raises(FaultExists, match=r"'latency_downstream' exists already"):
        fs.add(FaultSpec("latency", attributes={"ms": 2}), 12.0)
    with pytest.raises(FaultNotFound, match=r"no fault named 'x'; the faults are: "
                                            r"latency_downstream, drop_upstream"):
        fs.remove("x")
    v = fs.version
    fs.update("latency_downstream", {"attributes": {"ms": 3}})
    assert fs.version == v + 1 and a.spec.attributes["ms"] == 3.0
    assert [e.spec.name for e in fs.clear()] == ["latency_downstream", "drop_upstream"]
    assert len(fs) == 0


def test_time_window_counts_from_when_the_fault_was_added():
    fs = FaultSet()
    e = fs.add(FaultSpec("stall", start_s=2.0, duration_s=0.1), 5.0)
    assert (e.window_start, e.window_end) == (7.0, pytest.approx(7.1))
    assert [e.state(t) for t in (6.9, 7.05, 7.2)] == ["pending", "active", "expired"]


def test_the_docs_catalogue_every_type_and_attribute():
    doc = (REPO / "docs" / "faults.md").read_text()
    for t in FAULT_TYPES.values():
        assert re.search(rf"^\| `{t.name}` \|", doc, re.M), f"docs/faults.md lacks {t.name}"
        for a in t.attrs:
            assert f"`{a.name}`" in doc, f"docs/faults.md lacks attribute {a.name} of {t.name}"
    assert "## Expected behaviour matrix" in doc
