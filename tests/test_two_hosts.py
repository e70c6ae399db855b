"""Two hosts on one machine (`lfi two-hosts`): network namespaces, a router in each meshed over TLS on a link
with delay and loss, the actors on one side, the learner and overseer on the other. Every segment the actors
cut is stored exactly once. Needs root and `ip netns`; skipped, with the reason, elsewhere."""

import pytest

from services.lab.proofs.two_hosts import Link, TwoHostSettings, Unavailable, check_machine, run_two_hosts


def machine_reason() -> str | None:
    try:
        check_machine()
    except Unavailable as e:
        return str(e)
    return None


@pytest.mark.skipif(machine_reason() is not None, reason=f"two network namespaces: {machine_reason()}")
def test_a_secured_run_over_a_slow_lossy_link_stores_every_segment_exactly_once(tmp_path):
    s = TwoHostSettings(delay_ms=20, loss_percent=1, workdir=str(tmp_path / "2h"), prefix="lfit", iterations=1, minutes_per_iteration=0.2)
    outcome = run_two_hosts(s, timeout_s=400)
    print(outcome.line(s))
    assert outcome.link in (Link.netem, Link.wire)
    assert outcome.cut >= 2 and outcome.cut == outcome.stored == outcome.unique and outcome.spooled == 0
    if outcome.packets is not None:  # the wire counts what it dropped: the loss was real
        assert outcome.packets[1] > 0 and 0.002 < outcome.packets[1] / (outcome.packets[0] + outcome.packets[1]) < 0.05
    logs = (tmp_path / "2h" / "b" / "logs" / "router.log").read_text()
    assert "tls/10.77.0.1:7448" in logs  # host B's router reached host A's over TLS
