"""``tp-router``'s audit log of denied requests: its two pure parts.

Reading Zenoh's access-control log lines (as Zenoh 1.10 writes them) into denied
requests, and rate-limiting the audit lines. The real router is
``tests/process/test_router_audit_process.py``.
"""

from __future__ import annotations

from tp_common.router import (
    ACL_TARGET,
    UNMATCHED,
    AclLogParser,
    Denial,
    DenialAudit,
)

INTRUDER = "intruder"
CMD_VEL = "tp/robot1/operator/out/cmd_vel"
STRANGER = "3c46b09bc4c84cb6f883d020bdcba004"
MEMBER = "54968ee4cae9a96e23c15a1874489965"


def _line(thread: int, msg: str, target: str = ACL_TARGET) -> str:
    """One line of Zenoh's log, as its formatter writes it (no colours)."""
    return f"2026-12-15T00:59:56.130853Z TRACE rx-1 ThreadId({thread:02d}) {target}: {msg}"


def _verdict(zid: str, cn: str, allowed: bool, action: str, key: str, flow: str = "ingress") -> str:
    subjects = f"Interface(lo)+CertCommonName({cn})+Transport(Tls)+{zid}"
    word = "authorized" if allowed else "unauthorized"
    return f"{zid} on {subjects} is {word} to {action} ({flow}) on {key}"


def _feed(parser: AclLogParser, lines: list[str], now_s: float = 0.0) -> dict[Denial, int]:
    """Feed ``lines`` (all Zenoh's access control's); the requests denied, by kind."""
    out: dict[Denial, int] = {}
    for line in lines:
        found = parser.feed(line, now_s)
        assert found is not None, line
        for denial, n in found:
            out[denial] = out.get(denial, 0) + n
    for denial, n in parser.flush(now_s + 1.0):
        out[denial] = out.get(denial, 0) + n
    return out


def _cache_block(zid: str, cn: str, key: str, allowed: set[str], thread: int) -> list[str]:
    """Zenoh caching a key's verdicts for a session that matches two subjects
    (its own and the catch-all), the catch-all judged first."""
    lines = [_line(thread, f"ACL (ingress): caching permissions for `{key}` ...")]
    for action in (
        "Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber",
        "Declare/Undeclare Queryable", "Declare/Undeclare Liveliness Token",
        "Liveliness Query", "Declare Liveliness Subscriber",
    ):  # fmt: skip
        lines.append(_line(thread, _verdict(zid, cn, False, action, key)))
        lines.append(_line(thread, _verdict(zid, cn, action in allowed, action, key)))
    lines.append(_line(thread, f"ACL (egress): caching permissions for `{key}` ..."))
    return lines


def test_each_denied_put_of_a_stranger_is_one_denial() -> None:
    parser = AclLogParser()
    put = _line(8, _verdict(STRANGER, INTRUDER, False, "Put", CMD_VEL))
    assert _feed(parser, [put, put, put]) == {Denial(STRANGER, "put", CMD_VEL): 3}


def test_an_allowed_request_that_one_subject_refused_is_not_a_denial() -> None:
    parser = AclLogParser()
    # The catch-all subject says no, the operator's own subject then yes.
    no = _line(8, _verdict(MEMBER, "operator", False, "Put", CMD_VEL))
    yes = _line(8, _verdict(MEMBER, "operator", True, "Put", CMD_VEL))
    assert _feed(parser, [no, yes, no, yes]) == {}


def test_caching_a_key_is_not_a_request_and_tells_how_many_subjects_judge() -> None:
    parser = AclLogParser()
    key = "tp/robot1/channel/config"
    assert _feed(parser, _cache_block(MEMBER, "operator", key, {"Query"}, 9)) == {}
    # Two subjects judge each of the member's requests: four lines, two queries.
    delete = _line(9, _verdict(MEMBER, "operator", False, "Delete", key))
    assert _feed(parser, [delete] * 4) == {Denial(MEMBER, "delete", key): 2}


def test_a_cached_verdict_is_one_request_and_egress_is_not_reported() -> None:
    parser = AclLogParser()
    lines = [
        _line(8, f"Using cached result: {STRANGER} is unauthorized to Put (ingress) on {CMD_VEL}"),
        _line(8, f"Using cached result: {MEMBER} is authorized to Put (ingress) on {CMD_VEL}"),
        _line(8, f"Using cached result: {STRANGER} is unauthorized to Put (egress) on {CMD_VEL}"),
        _line(8, _verdict(STRANGER, INTRUDER, False, "Put", CMD_VEL, flow="egress")),
        _line(
            9,
            f"Using cached result: {STRANGER} is unauthorized to Declare Subscriber (ingress) "
            "on tp/robot1/truth",
        ),
    ]
    assert _feed(parser, lines) == {
        Denial(STRANGER, "put", CMD_VEL): 1,
        Denial(STRANGER, "declare_subscriber", "tp/robot1/truth"): 1,
    }


def test_runs_on_different_threads_do_not_mix_and_end_when_quiet() -> None:
    parser = AclLogParser()
    a = _line(8, _verdict(STRANGER, INTRUDER, False, "Put", CMD_VEL))
    b = _line(9, _verdict(MEMBER, "operator", False, "Put", CMD_VEL))
    yes_b = _line(9, _verdict(MEMBER, "operator", True, "Put", CMD_VEL))
    for line in (a, b, a, yes_b):
        assert parser.feed(line, 0.0) == []
    assert parser.flush(0.05) == []  # a run may still be going on
    assert parser.flush(0.5) == [(Denial(STRANGER, "put", CMD_VEL), 2)]


def test_other_lines_are_not_the_audit_s() -> None:
    parser = AclLogParser()
    assert parser.feed(_line(1, "Accepted TLS connection", "zenoh_link_tls::unicast"), 0.0) is None
    assert parser.feed("not a log line at all", 0.0) is None
    assert parser.feed(_line(1, "Access control is enabled"), 0.0) == []
    unmatched = (
        f"{STRANGER} did not match any configured ACL subject. Default permission `Deny` "
        "will be applied on all messages"
    )
    assert parser.feed(_line(5, unmatched), 0.0) == [(Denial(STRANGER, UNMATCHED, "**"), 1)]


def test_audit_logs_the_first_denial_at_once_and_counts_the_rest() -> None:
    audit = DenialAudit(lambda zid: f"intruder (zid {zid})", window_s=1.0)
    d = Denial(STRANGER, "put", CMD_VEL)
    lines = audit.denied(d, 1, 0.0)
    assert lines == [f"denied put on {CMD_VEL} by intruder (zid {STRANGER})"]
    for i in range(999):
        assert audit.denied(d, 1, 0.001 * i) == []
    assert audit.tick(0.5) == []
    assert audit.tick(1.0) == [f"{lines[0]}: 999 more within 1 s"]
    assert audit.tick(2.0) == []
    # A new window starts with a line at once.
    assert audit.denied(d, 1, 3.0) == lines


def test_audit_lines_are_capped_in_all_and_what_is_left_out_is_counted() -> None:
    audit = DenialAudit(lambda zid: zid, lines_per_s=10.0, burst=20.0)
    lines = []
    for i in range(1000):
        lines += audit.denied(Denial(STRANGER, "put", f"tp/k{i}"), 1, 0.0)
    assert len(lines) == 20
    assert (
        audit.tick(1.0)[-1] == "audit: 980 denied requests not logged (more than 10 audit lines/s)"
    )


def test_audit_waits_for_the_link_that_names_a_zid_and_escapes_keys() -> None:
    known: dict[str, str] = {}
    audit = DenialAudit(known.get, hold_s=1.0)
    key = "tp/x\n2026 FORGED"
    assert audit.denied(Denial(STRANGER, "put", key), 1, 0.0) == []
    known[STRANGER] = "intruder (zid ...)"
    assert audit.tick(0.1) == ["denied put on tp/x\\n2026 FORGED by intruder (zid ...)"]
    # A zid no link ever had is said so, after the wait.
    assert audit.denied(Denial("0123", "put", CMD_VEL), 1, 0.2) == []
    assert audit.tick(0.5) == []
    assert audit.tick(1.3) == [f"denied put on {CMD_VEL} by zid 0123 (no such link)"]


def test_audit_memory_is_bounded() -> None:
    audit = DenialAudit(lambda zid: zid, max_keys=16, lines_per_s=1e9, burst=1e9)
    for i in range(10_000):
        audit.denied(Denial(STRANGER, "put", f"tp/k{i}"), 2, 0.0)
    assert len(audit._windows) == 16
    assert audit.unlogged == (10_000 - 16)
