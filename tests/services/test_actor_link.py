"""The actor's overseer link on a real loopback router: a state whose verdict does not come is sent again, with a
doubling wait, and after the verdict timeout the link gives up with a clear error rather than wait for ever."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import pytest
import zenoh

from common import keys
from common.bus import STATE_PRIORITY, open_session
from fault_helpers import BASE
from services.actor.service import BusOverseerLink, OverseerSilent, Stopped
from services.actor.settings import LinkSettings
from zenoh_helpers import RouterThread, wait_until

RUN = "link"


def test_a_state_without_a_verdict_is_sent_again_doubling_and_the_link_gives_up_at_the_timeout(caplog):
    with RouterThread() as router, open_session(router.client_options()) as actor, open_session(router.client_options()) as watcher:
        seen: list[float] = []
        sub = watcher.declare_subscriber(keys.actor_state(RUN, "car-0"), lambda s: seen.append(time.monotonic()))
        link = BusOverseerLink(actor, RUN, "car-0", threading.Event(), LinkSettings(verdict_wait_log_s=10.0, resend_s=0.1, verdict_timeout_s=1.6))
        assert wait_until(lambda: (link.send(0, BASE), len(seen))[1] > 0, timeout=5)  # routed
        time.sleep(0.2)
        seen.clear()
        start = time.monotonic()
        link.send(0, dataclasses.replace(BASE, step=1))
        with caplog.at_level(logging.WARNING), pytest.raises(OverseerSilent, match=r"no verdict for episode 0 step 1 in 2 s, its state sent 4 times"):
            link.receive(0, 1)
        took = time.monotonic() - start
        publisher = link._publisher  # the states, first and sent again, all through one publisher: the states' QoS
        assert (str(publisher.key_expr), publisher.priority, publisher.congestion_control) == (
            keys.actor_state(RUN, "car-0"),
            STATE_PRIORITY,
            zenoh.CongestionControl.DROP,
        )
        link.close()
        sub.undeclare()
    gaps = [b - a for a, b in zip(seen, seen[1:])]
    assert len(seen) == 5, seen  # sent once, then again after 0.1, 0.2, 0.4 and 0.8 s
    assert [round(g, 1) for g in gaps] == pytest.approx([0.1, 0.2, 0.4, 0.8], abs=0.1), gaps
    assert 1.6 <= took < 2.5 and caplog.text.count("sending its state again") == 4


def test_a_stop_ends_the_wait_at_once():
    with RouterThread() as router, open_session(router.client_options()) as actor:
        stop = threading.Event()
        link = BusOverseerLink(actor, RUN, "car-0", stop)
        threading.Timer(0.2, stop.set).start()
        start = time.monotonic()
        with pytest.raises(Stopped):
            link.receive(0, 0)
        assert time.monotonic() - start < 1.0
        link.close()
