"""The fuzz generators on their own: every payload they make is refused by the
decoders or the command gate (so the process tests in ``test_fuzz_process.py``
feed the real processes nothing valid by accident)."""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np
import pytest

from remote_site.safety import CommandGate
from tp_common.config import load_config
from tp_common.wire import (
    BadMessages,
    CmdVel,
    WireError,
    decode_cmd_vel,
    decode_estop,
    decode_pose,
)

#: Seed of every generator in this file.
SEED = 8


#: The fields of each message: name -> kind. Optional fields are listed apart.
FIELDS: dict[str, dict[str, str]] = {
    "cmd_vel": {"ver": "ver", "seq": "uint", "stamp_ns": "uint", "linear": "float",
                "angular": "float", "sender": "str"},
    "estop": {"ver": "ver", "seq": "uint", "stamp_ns": "uint", "engage": "bool"},
    "pose": {"ver": "ver", "seq": "uint", "stamp_ns": "uint", "step": "int", "x": "float",
             "y": "float", "yaw": "float", "cmd_seq": "int", "cov": "cov"},
}  # fmt: skip


OPTIONAL = {"sender", "cmd_seq", "cov"}


#: Values of the wrong type for each kind of field (bool is not a number; an
#: int is a valid float).
WRONG_TYPES: dict[str, list[Any]] = {
    "ver": ["1", 1.0, True, None, [1], {"v": 1}, b"\x01"],
    "uint": [1.5, "1", True, False, None, [1], {"a": 1}, b"\x01", float("nan")],
    "int": [1.5, "1", True, None, [1], {"a": 1}, b"\x01"],
    "float": ["0.1", True, False, None, [0.1], {"x": 1.0}, b"x"],
    "bool": [1, 0, "true", None, 1.0, [True], b"\x01"],
    "str": [5, 1.5, None, True, ["a"], {"a": "b"}, b"bytes", "s" * 129],
    "cov": [[0.0] * 8, [0.0] * 10, ["0"] * 9, [True] * 9, [None] * 9, {"c": 1}, "cov", 1.0,
            [[0.0] * 3] * 3],
}  # fmt: skip


#: Categories of bad payloads and their weights (the rest of a category's
#: weight shares out the huge ones, which cost the most to send and parse).
CATEGORIES = {
    "random bytes": 10, "truncated": 12, "wrong type": 18, "non-finite": 8, "other ver": 6,
    "missing field": 8, "negative header": 4, "not a map": 6, "non-string key": 2,
    "trailing bytes": 4, "deep nesting": 1, "huge array": 0.3, "too large": 0.02,
    "mutated": 18, "absurd speed": 3, "stale": 3,
}  # fmt: skip


#: Categories that are valid msgpack maps of the right shape but refused by the
#: robot's command gate, not by the decoder: only for commands.
GATE_ONLY = {"absurd speed", "stale"}


def valid_message(topic: str, rng: np.random.Generator, seq: int) -> dict[str, Any]:
    """A valid message of ``topic`` (as a dict), with random contents."""
    head: dict[str, Any] = {"ver": 1, "seq": seq, "stamp_ns": time.time_ns()}
    if topic == "cmd_vel":
        return head | {"linear": float(rng.normal(0, 0.3)), "angular": float(rng.normal(0, 0.3)),
                       "sender": "fuzz"}  # fmt: skip
    if topic == "estop":
        return head | {"engage": bool(rng.random() < 0.5)}
    return head | {"step": seq, "x": float(rng.normal()), "y": float(rng.normal()),
                   "yaw": float(rng.uniform(-3, 3)), "cmd_seq": seq - 1,
                   "cov": [float(v) for v in rng.random(9)]}  # fmt: skip


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class BadPayloads:
    """A seeded, endless source of payloads that ``topic``'s receiver must refuse.

    Parameters
    ----------
    topic : ``cmd_vel``, ``estop`` or ``pose`` (the truth is a pose).
    rng : the generator (seeded).
    decodes : whether the receiver's decoder takes a payload; random and
        mutated payloads that it takes are not bad, and are drawn again.
    """

    def __init__(
        self, topic: str, rng: np.random.Generator, decodes: Callable[[bytes], bool]
    ) -> None:
        self.topic = topic
        self._rng = rng
        self._decodes = decodes
        self._fields = FIELDS[topic]
        names = [c for c in CATEGORIES if topic == "cmd_vel" or c not in GATE_ONLY]
        w = np.array([CATEGORIES[c] for c in names])
        self._names = names
        self._cum = np.cumsum(w / w.sum())
        self._seq = 0
        self.counts: Counter[str] = Counter()

    def __iter__(self) -> Iterator[bytes]:
        return self

    def __next__(self) -> bytes:
        category = self._names[int(np.searchsorted(self._cum, self._rng.random()))]
        self.counts[category] += 1
        return self.make(category)

    def _valid(self) -> dict[str, Any]:
        self._seq += 1
        return valid_message(self.topic, self._rng, self._seq)

    def _pick(self, items: list[Any]) -> Any:
        return items[int(self._rng.integers(len(items)))]

    def _field(self, m: dict[str, Any], required: bool = False) -> str:
        names = [k for k in m if not (required and k in OPTIONAL)]
        return str(self._pick(names))

    def make(self, category: str) -> bytes:
        """One bad payload of ``category``."""
        rng = self._rng
        m = self._valid()
        if category == "random bytes":
            while True:
                b = rng.bytes(int(rng.integers(0, 256)))
                if not self._decodes(b):
                    return b
        if category == "truncated":
            b = _pack(m)
            return b[: int(rng.integers(0, len(b)))]
        if category == "wrong type":
            name = self._field(m)
            m[name] = self._pick(WRONG_TYPES[self._fields[name]])
            return _pack(m)
        if category == "non-finite":
            floats = [k for k, kind in self._fields.items() if kind in ("float", "cov")]
            value = self._pick([math.nan, math.inf, -math.inf])
            if not floats:  # an e-stop has no float: a non-finite where an int goes
                m["seq"] = value
            else:
                name = self._pick(floats)
                if self._fields[name] == "cov":
                    m[name][int(rng.integers(9))] = value
                else:
                    m[name] = value
            return _pack(m)
        if category == "other ver":
            m["ver"] = self._pick([0, 2, -1, 3, 255, 2**32])
            return _pack(m)
        if category == "missing field":
            del m[self._field(m, required=True)]
            return _pack(m)
        if category == "negative header":
            m[self._pick(["seq", "stamp_ns"])] = -int(rng.integers(1, 2**40))
            return _pack(m)
        if category == "not a map":
            return _pack(self._pick([list(m.values()), 1, -5, "pose", None, b"\x00" * 9, 1.5,
                                     True, [m]]))  # fmt: skip
        if category == "non-string key":
            m[int(rng.integers(0, 100))] = 1
            return _pack(m)
        if category == "trailing bytes":
            return _pack(m) + rng.bytes(int(rng.integers(1, 16)))
        if category == "deep nesting":
            return b"\x91" * int(rng.integers(2000, 20_000)) + b"\xc0"
        if category == "huge array":
            name = self._field(m)
            m[name] = rng.random(int(rng.integers(1000, 20_000))).tolist()
            return _pack(m)
        if category == "too large":
            m["pad"] = b"\x00" * int(rng.integers(1 << 20, (1 << 20) + 65536))
            return _pack(m)
        if category == "mutated":
            return self._mutate(_pack(m))
        if category == "absurd speed":
            m[self._pick(["linear", "angular"])] = float(rng.choice([-1, 1])) * float(
                10.0 ** rng.uniform(2.01, 300)
            )
            return _pack(m)
        if category == "stale":
            m["stamp_ns"] = time.time_ns() - int(rng.integers(10, 10_000)) * 10**9
            return _pack(m)
        raise ValueError(category)

    def _mutate(self, b: bytes) -> bytes:
        rng = self._rng
        while True:
            out = bytearray(b)
            for _ in range(int(rng.integers(1, 9))):
                i = int(rng.integers(0, len(out))) if out else 0
                op = int(rng.integers(4))
                if op == 0 and out:
                    out[i] ^= 1 << int(rng.integers(8))
                elif op == 1 and out:
                    out[i] = int(rng.integers(256))
                elif op == 2:
                    out.insert(i, int(rng.integers(256)))
                elif out:
                    del out[i]
            if not self._decodes(bytes(out)):
                return bytes(out)


def _decodes(decode: Callable[[bytes], object]) -> Callable[[bytes], bool]:
    def check(b: bytes) -> bool:
        try:
            decode(b)
        except WireError:
            return False
        return True

    return check


DECODERS: dict[str, Callable[[bytes], object]] = {
    "cmd_vel": decode_cmd_vel,
    "estop": decode_estop,
    "pose": decode_pose,
}


def bad_payloads(topic: str, salt: int) -> BadPayloads:
    """The seeded generator of bad payloads for ``topic``."""
    rng = np.random.default_rng([SEED, salt])
    return BadPayloads(topic, rng, _decodes(DECODERS[topic]))


@pytest.mark.parametrize("topic", list(FIELDS))
def test_every_generated_payload_is_refused_by_the_decoders_or_the_gate(topic: str) -> None:
    """Without the network: the wire decoders refuse every bad payload with a
    WireError (anything else would escape a subscriber), and the command gate
    refuses the decodable bad commands."""
    gen = bad_payloads(topic, 99)
    bad = BadMessages(logging.getLogger("fuzz"))
    gate = CommandGate(load_config().robot, 0.25, bad, max_command_age_s=1.0)
    n = 10_000
    for category in CATEGORIES:  # every category at least a few times
        for _ in range(20 if category not in GATE_ONLY or topic == "cmd_vel" else 0):
            _refused(topic, gen.make(category), gate)
    for payload in (next(gen) for _ in range(n)):
        _refused(topic, payload, gate)
    assert sum(gen.counts.values()) == n
    assert set(gen.counts) >= set(CATEGORIES) - GATE_ONLY - {"too large"}
    assert bad.total == sum(gen.counts[c] for c in GATE_ONLY) + 20 * len(GATE_ONLY) * (
        topic == "cmd_vel"
    )


def _refused(topic: str, payload: bytes, gate: CommandGate) -> None:
    try:
        msg = DECODERS[topic](payload)
    except WireError:
        return
    assert topic == "cmd_vel" and isinstance(msg, CmdVel), (topic, payload[:80])
    assert not gate.offer(msg, time.monotonic(), time.time_ns()), payload[:80]
