"""The embedded chaincode stub: key/value validation and read-write set recording."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.ledger.api import ContractError, Creator
from uwbledger.ledger.embedded.stub import MAX_KEY_LEN, MAX_VALUE_BYTES, EmbeddedStub, MemoryState, RWSet


def _stub(state: MemoryState | None = None) -> tuple[EmbeddedStub, RWSet]:
    rw = RWSet()
    return EmbeddedStub(state or MemoryState(), "cc", rw, Creator("Org1MSP", b"x"), "tx", (1, 2), "ch", {}), rw


class StrKey(str):
    pass


@pytest.mark.parametrize("key", ["", "\x00abc", 5, None, b"bytes", "k" * (MAX_KEY_LEN + 1)])
def test_invalid_keys_are_refused_by_get_and_put(key):
    stub, rw = _stub()
    with pytest.raises(ContractError, match="invalid state key"):
        stub.get_state(key)
    with pytest.raises(ContractError, match="invalid state key"):
        stub.put_state(key, b"v")
    assert rw == RWSet()


@pytest.mark.parametrize("value, msg", [(b"", "non-empty bytes"), ("text", "non-empty bytes"), (None, "non-empty bytes"),
                                        (bytearray(), "non-empty bytes"),
                                        (b"v" * (MAX_VALUE_BYTES + 1), "exceeds")])
def test_invalid_values_are_refused(value, msg):
    stub, rw = _stub()
    with pytest.raises(ContractError, match=msg):
        stub.put_state("k", value)
    assert rw.writes == {}


def test_reads_record_versions_and_writes_are_bytes():
    state = MemoryState()
    state.values[("cc", "a")] = (b"1", (3, 4))
    stub, rw = _stub(state)
    assert stub.get_state("a") == b"1" and stub.get_state("b") is None
    assert stub.get_state(StrKey("a")) == b"1"  # a str subclass is a valid key
    stub.put_state("a", bytearray(b"2"))
    stub.put_state("c", b"3")
    assert rw.reads == {("cc", "a"): (3, 4), ("cc", "b"): None}
    assert rw.writes == {("cc", "a"): b"2", ("cc", "c"): b"3"}
    assert all(type(v) is bytes for v in rw.writes.values())
    assert stub.get_state("a") == b"1"  # a transaction does not read its own writes


@settings(max_examples=200, deadline=None)
@given(key=st.one_of(st.text(max_size=8),
                     st.integers(MAX_KEY_LEN - 2, MAX_KEY_LEN + 2).map(lambda n: "k" * n)))
def test_key_rule(key):
    stub, _ = _stub()
    valid = 0 < len(key) <= MAX_KEY_LEN and not key.startswith("\x00")
    try:
        stub.put_state(key, b"v")
        ok = True
    except ContractError:
        ok = False
    assert ok == valid


class _Returns:
    name = "cc"

    def __init__(self, value):
        self.value = value

    def invoke(self, stub, function, args):
        stub.put_state("k", b"v")
        return self.value


class BytesSub(bytes):
    pass


@pytest.mark.parametrize("value", [b"r", bytearray(b"r"), BytesSub(b"r")])
def test_simulate_returns_plain_bytes(value):
    from uwbledger.ledger.embedded.stub import simulate

    result, rw = simulate(MemoryState(), {"cc": _Returns(value)}, "cc", "F", [], Creator("Org1MSP", b"x"), "tx",
                          (1, 2), "ch")
    assert type(result) is bytes and result == b"r"
    assert rw.writes == {("cc", "k"): b"v"}


@pytest.mark.parametrize("value", ["text", None, 5])
def test_simulate_refuses_a_result_that_is_not_bytes(value):
    from uwbledger.ledger.embedded.stub import simulate

    with pytest.raises(ContractError, match="not bytes"):
        simulate(MemoryState(), {"cc": _Returns(value)}, "cc", "F", [], Creator("Org1MSP", b"x"), "tx", (1, 2), "ch")


def test_nested_call_shares_the_rwset_and_sees_committed_state_only():
    """invoke_chaincode: the callee's reads and writes land in the caller's read-write set, in its own namespace."""
    state = MemoryState()
    state.values[("other", "a")] = (b"1", (5, 0))

    class Callee:
        name = "other"

        def invoke(self, stub, function, args):
            assert (function, list(args)) == ("Get", [b"a"])
            stub.put_state("b", b"2")
            return stub.get_state("a")

    class Caller:
        name = "cc"

        def invoke(self, stub, function, args):
            return stub.invoke_chaincode("other", [b"Get", b"a"])

    from uwbledger.ledger.embedded.stub import simulate

    result, rw = simulate(state, {"cc": Caller(), "other": Callee()}, "cc", "F", [], Creator("Org1MSP", b"x"),
                          "tx", (1, 2), "ch")
    assert result == b"1"
    assert rw.reads == {("other", "a"): (5, 0)} and rw.writes == {("other", "b"): b"2"}
    stub, _ = _stub()
    with pytest.raises(AttributeError):
        stub.extra = 1  # slotted: a typo'd attribute cannot silently shadow the view
