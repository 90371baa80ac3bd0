"""Invariants over the key registry: every key parses back, no two kinds overlap, rates make sense."""

from __future__ import annotations

import itertools

import pytest

import vogs_cp.protocol as protocol
from vogs_cp.protocol import keys

FIELDS = {"agent": "641", "src": "-1", "dst": "650"}


def concrete(name: str, run: str = "run_1") -> str:
    spec = keys.REGISTRY[name]
    return keys.key(name, run=run, **{f: v for f, v in FIELDS.items() if "{" + f + "}" in spec.template})


@pytest.mark.parametrize("name", sorted(keys.REGISTRY))
def test_every_key_parses_back_to_its_fields(name):
    spec = keys.REGISTRY[name]
    parsed = keys.parse(name, concrete(name))
    expected = {"run": "run_1", **{f: v for f, v in FIELDS.items() if "{" + f + "}" in spec.template}}
    assert parsed == expected
    assert spec.name == name
    assert spec.rate_hz is None or spec.rate_hz > 0
    assert spec.message == "liveliness" or isinstance(getattr(protocol, spec.message), type)
    assert concrete(name).startswith(f"{keys.ROOT}/run_1/")


def test_no_two_kinds_overlap():
    for a, b in itertools.permutations(keys.REGISTRY, 2):
        with pytest.raises(ValueError):
            keys.parse(b, concrete(a))


def test_wildcards_are_zenoh_single_chunk_stars_and_runs_are_isolated():
    assert keys.wildcard("tx", run="r") == "vogs/r/tx/*/*"
    assert keys.wildcard("rx", run="r", dst="650") == "vogs/r/rx/650/*"
    assert keys.parse("tx", concrete("tx", run="a"))["run"] == "a"
    assert concrete("tx", run="a") != concrete("tx", run="b")


@pytest.mark.parametrize("bad", ["a/b", "*", "x$", "", "a b", "#"])
def test_ids_that_would_change_a_key_expression_are_rejected(bad):
    with pytest.raises(ValueError):
        keys.key("beacon", run="r", agent=bad)
    with pytest.raises(ValueError):
        keys.key("clock", run=bad)


@pytest.mark.parametrize("identity", ["641", "-1", "launcher", "broker"])
def test_a_login_names_its_identity_and_run_and_reads_back(identity):
    user = keys.login_user(run="run_1", identity=identity)
    assert user == f"{identity}@vogs-run_1" and keys.login_identity(user, run="run_1") == identity
    with pytest.raises(ValueError, match="is not IDENTITY@vogs-run_2"):
        keys.login_identity(user, run="run_2")  # another run's login names no identity here


def test_every_key_of_a_run_is_under_its_wildcard():
    assert keys.run_wildcard("run_1") == f"{keys.ROOT}/run_1/**"
    assert all(concrete(name).startswith(keys.run_wildcard("run_1")[:-2]) for name in keys.REGISTRY)
