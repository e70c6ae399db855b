"""docs/bus.md's plain client on a secured run's bus, run as it is printed there: `login`
(the monitor's user and password from the run's secrets as Zenoh's transport/auth/usrpwd)
and `read` (a message as plain Python) follow what the learner publishes through a
secured router of the run; without the login, or with a wrong password, the router
refuses the session."""

from __future__ import annotations

import json
import re
import threading
from pathlib import Path

import pytest
import zenoh

from common import codec, keys
from common.bus import open_session, put_reliable
from services.lab.launcher.credentials import make_secrets
from zenoh_helpers import RouterThread, wait_until

ROOT = Path(__file__).resolve().parents[2]
RUN = "plain"


def snippet(defines: str) -> dict:
    """The ```python block of README.md or docs/*.md that defines `defines`, executed."""
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for code in re.findall(r"```python\n(.*?)```", doc.read_text(encoding="utf-8"), re.S):
            if f"def {defines}(" in code:
                namespace: dict = {}
                exec(compile(code, str(doc), "exec"), namespace)
                return namespace
    raise AssertionError(f"no python block defines {defines}()")


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    secrets = make_secrets(RUN, tmp_path_factory.mktemp("run") / "secrets", ["car-0"])
    with RouterThread(secrets=secrets.root) as router:
        yield router


def test_the_readme_login_follows_a_secured_run(secured):
    login, read = snippet("login")["login"], snippet("read")["read"]
    got: list[tuple[str, dict]] = []
    with login(str(secured.secrets), secured.endpoint) as plain, open_session(secured.client_options("learner")) as learner:
        plain.declare_subscriber(f"lfi/{RUN}/**", lambda s: got.append((str(s.key_expr), read(s.payload.to_bytes()))))
        threading.Event().wait(0.3)  # the subscription reaches the router
        put_reliable(learner, keys.metrics(RUN, "learner", "main"), codec.encode_metrics("learner", "main", {"iteration/loss": 1.25}))
        assert wait_until(lambda: got, timeout=5)
    (key, msg), *_ = got
    assert key == f"lfi/{RUN}/learner/main/metrics" and msg["kind"] == "metrics" and msg["values"] == {"iteration/loss": 1.25}


def test_without_the_login_or_with_a_wrong_password_the_router_refuses(secured, tmp_path):
    with pytest.raises(zenoh.ZError):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([secured.endpoint]))
        zenoh.open(conf)
    me = json.loads((secured.secrets / "users" / "monitor.json").read_text())
    wrong = tmp_path / "secrets"
    (wrong / "users").mkdir(parents=True)
    (wrong / "users" / "monitor.json").write_text(json.dumps({**me, "password": "not-" + me["password"]}))
    with pytest.raises(zenoh.ZError):
        snippet("login")["login"](str(wrong), secured.endpoint)
