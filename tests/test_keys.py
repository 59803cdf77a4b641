"""Tests of rl_service.net.keys: the keys, their parsers, and that zenoh accepts them."""

import pytest
import zenoh

from rl_service.net.keys import (
    ROLE_DISPATCHER,
    ROLE_INFER,
    ROLE_LEARNER,
    ROLE_ROUTER,
    ROLE_SIM_WORKER,
    ROLES,
    Keys,
)


def test_roles():
    assert ROLES == ("sim_worker", "infer_server", "learner", "router", "dispatcher")
    assert (ROLE_SIM_WORKER, ROLE_INFER, ROLE_LEARNER, ROLE_ROUTER, ROLE_DISPATCHER) == ROLES


def test_keys_in_the_default_namespace():
    k = Keys()
    assert k.alive(ROLE_SIM_WORKER, "w0") == "navrl/alive/sim_worker/w0"
    assert k.alive_all() == "navrl/alive/**"
    assert k.alive_all(ROLE_INFER) == "navrl/alive/infer_server/*"
    assert k.status(ROLE_LEARNER, "l0") == "navrl/status/learner/l0"
    assert k.status_all() == "navrl/status/**"
    assert k.jobs("w3") == "navrl/jobs/w3"
    assert k.results() == "navrl/results"
    assert k.failures() == "navrl/failures"
    assert k.infer("s1") == "navrl/infer/s1"
    assert k.infer_all() == "navrl/infer/*"
    assert k.weights() == "navrl/weights"


def test_nested_namespace():
    k = Keys("lab/run-7")
    assert k.jobs("w0") == "lab/run-7/jobs/w0"
    assert k.parse_alive("lab/run-7/alive/router/r0") == ("router", "r0")


def test_parse_round_trips():
    k = Keys("ns")
    for role in ROLES:
        assert k.parse_alive(k.alive(role, "host-1.pid42")) == (role, "host-1.pid42")
        assert k.parse_status(k.status(role, "p_9")) == (role, "p_9")
    assert k.parse_alive(zenoh.KeyExpr(k.alive(ROLE_LEARNER, "x"))) == (ROLE_LEARNER, "x")


@pytest.mark.parametrize(
    "key",
    [
        "other/alive/learner/l0",  # another namespace
        "ns/status/learner/l0",  # another topic
        "ns/alive/learner",  # no id
        "ns/alive/learner/l0/extra",  # too deep
        "ns/alive/learner/",  # empty id
        "ns/alive/*/l0",  # a wildcard, not a key
        "nsx/alive/learner/l0",
    ],
)
def test_parse_rejects_foreign_keys(key):
    with pytest.raises(ValueError, match="expected"):
        Keys("ns").parse_alive(key)


@pytest.mark.parametrize(
    ("namespace", "what"),
    [
        ("", "non-empty"),
        ("/navrl", "leading or trailing"),
        ("navrl/", "leading or trailing"),
        ("a//b", "non-empty chunks"),
        ("nav*", "'*'"),
        ("a/**", "'*'"),
        ("a/$*", "'*'"),
        ("a#b", "'#'"),
        ("a?b", "'?'"),
        ("a b", "whitespace"),
        ("a\tb", "whitespace"),
        ("@admin", "'@'"),
    ],
)
def test_bad_namespaces_are_rejected(namespace, what):
    with pytest.raises(ValueError, match="namespace") as info:
        Keys(namespace)
    assert what in str(info.value)
    assert repr(namespace) in str(info.value) or namespace == ""


@pytest.mark.parametrize(
    ("call", "what"),
    [
        (lambda k: k.jobs("a/b"), "worker_id"),
        (lambda k: k.jobs(""), "worker_id"),
        (lambda k: k.jobs("*"), "worker_id"),
        (lambda k: k.jobs("**"), "worker_id"),
        (lambda k: k.infer("s 1"), "server_id"),
        (lambda k: k.infer("$*"), "server_id"),
        (lambda k: k.alive("bad/role", "x"), "role"),
        (lambda k: k.alive(ROLE_LEARNER, "x#1"), "id"),
        (lambda k: k.status(ROLE_LEARNER, "@x"), "id"),
        (lambda k: k.alive_all("*"), "role"),
        (lambda k: k.jobs(3), "worker_id"),
    ],
)
def test_bad_ids_are_rejected_naming_the_argument(call, what):
    with pytest.raises(ValueError) as info:
        call(Keys())
    assert str(info.value).startswith(f"{what}: expected")


def _all_keys(k):
    concrete = [
        k.alive(ROLE_SIM_WORKER, "w0"),
        k.alive(ROLE_INFER, "s0"),
        k.status(ROLE_LEARNER, "l0"),
        k.jobs("w0"),
        k.results(),
        k.failures(),
        k.infer("s0"),
        k.weights(),
    ]
    patterns = [k.alive_all(), k.alive_all(ROLE_SIM_WORKER), k.status_all(), k.infer_all()]
    return concrete, patterns


@pytest.mark.parametrize("namespace", ["navrl", "lab/run-7"])
def test_keys_are_zenoh_key_expressions(namespace):
    concrete, patterns = _all_keys(Keys(namespace))
    for key in concrete + patterns:
        assert str(zenoh.KeyExpr(key)) == key  # valid and already in canonical form
    K = zenoh.KeyExpr
    k = Keys(namespace)
    cases = [
        (k.alive_all(), k.alive(ROLE_SIM_WORKER, "w0"), True),
        (k.alive_all(), k.alive(ROLE_INFER, "s0"), True),
        (k.alive_all(ROLE_SIM_WORKER), k.alive(ROLE_SIM_WORKER, "w0"), True),
        (k.alive_all(ROLE_SIM_WORKER), k.alive(ROLE_INFER, "s0"), False),
        (k.status_all(), k.status(ROLE_LEARNER, "l0"), True),
        (k.status_all(), k.alive(ROLE_LEARNER, "l0"), False),
        (k.infer_all(), k.infer("s0"), True),
        (k.infer_all(), k.jobs("s0"), False),
        (k.alive_all(), Keys("other").alive(ROLE_SIM_WORKER, "w0"), False),
    ]
    for pattern, key, hit in cases:
        assert K(pattern).intersects(K(key)) is hit, (pattern, key)
        assert K(pattern).includes(K(key)) is hit, (pattern, key)


def test_distinct_topics_never_intersect():
    concrete, _ = _all_keys(Keys())
    K = zenoh.KeyExpr
    for i, a in enumerate(concrete):
        for b in concrete[i + 1 :]:
            assert not K(a).intersects(K(b)), (a, b)


def test_announcement_keys():
    k = Keys("ns")
    assert k.announce(ROLE_SIM_WORKER, "w0") == "ns/announce/sim_worker/w0"
    assert k.announce_all() == "ns/announce/**"
    assert k.announce_all(ROLE_INFER) == "ns/announce/infer_server/*"
    assert k.parse_announce(k.announce(ROLE_LEARNER, "l0")) == (ROLE_LEARNER, "l0")
    with pytest.raises(ValueError, match="announce"):
        k.parse_announce(k.alive(ROLE_LEARNER, "l0"))
    with pytest.raises(ValueError, match="id"):
        k.announce(ROLE_LEARNER, "a/b")
