"""deploy/zenoh-car.json5 for real: mTLS and the access-control list on loopback.

Certificates from a throw-away CA (openssl): the car (CN car1.amdrive), an operator, the
perception stack and an intruder whose certificate is signed by the same CA but whose CN is in
no ACL subject. The car runs the real TelemetryPublisher and ZenohInputs.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from drive_zenoh_helpers import free_port, wait_for

from drive.config import ZenohConfig
from drive.errors import TelemetryError
from drive.messages import SafetyEventMsg, key
from drive.telemetry import TelemetryPublisher, open_session
from drive.zenoh_inputs import InputStore, ZenohInputs

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
NAMES = ("car1", "operator", "perception", "intruder")

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("tls")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=amdrive-test-ca", cwd=d)  # fmt: skip
    for name in NAMES:
        (d / f"{name}.ext").write_text(
            "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
            "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n"
        )
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}.amdrive", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2",
                 "-extfile", f"{name}.ext", cwd=d)  # fmt: skip
    # the car's config exactly as deployed, with the certificate folder moved
    text = (DEPLOY / "zenoh-car.json5").read_text().replace("/etc/amdrive/tls/", f"{d}/")
    (d / "car.json5").write_text(text)
    return d


def _client(pki: Path, name: str | None, port: int) -> Any:
    tls: dict[str, Any] = {"root_ca_certificate": str(pki / "ca.pem")}
    if name is not None:
        tls |= {
            "connect_certificate": str(pki / f"{name}.pem"),
            "connect_private_key": str(pki / f"{name}.key"),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
    path = pki / f"client-{name}.json5"
    path.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    cfg = ZenohConfig(mode="client", listen=(), connect=(f"tls/127.0.0.1:{port}",),
                      config_file=str(path))  # fmt: skip
    return open_session(cfg)


def _drain(sub: Any) -> list[Any]:
    out = []
    while (sample := sub.try_recv()) is not None:
        out.append(sample)
    return out


def test_mtls_and_acl_of_the_car(pki: Path) -> None:
    import zenoh

    port = free_port()
    car_cfg = ZenohConfig(listen=(f"tls/127.0.0.1:{port}",), config_file=str(pki / "car.json5"))
    store = InputStore(max_age_s=5.0)
    with (
        open_session(car_cfg) as car,
        _client(pki, "operator", port) as operator,
        _client(pki, "perception", port) as perception,
        _client(pki, "intruder", port) as intruder,
    ):
        inputs = ZenohInputs(car, "car1", store)
        pub = TelemetryPublisher(car, "car1")
        ring = zenoh.handlers.RingChannel
        op_sub = operator.declare_subscriber("amdrive/car1/**", ring(256))
        in_sub = intruder.declare_subscriber("amdrive/car1/**", ring(256))
        goal_key = key("car1", "input/goal")
        car_goals = car.declare_subscriber(goal_key, ring(1024))
        good = perception.declare_publisher(goal_key)
        evil = intruder.declare_publisher(goal_key)
        got: list[Any] = []
        try:

            def exchange() -> bool:
                msg = SafetyEventMsg(stamp_ns=1, kind="transition", state_from="A",
                                     state_to="B", reason="acl", detail="")  # fmt: skip
                pub.publish("safety/event", msg)
                now = time.time_ns()
                good.put(json.dumps({"stamp_ns": now, "x_m": 1.0, "y_m": 0.0,
                                     "theta_rad": 0.0}).encode())  # fmt: skip
                evil.put(json.dumps({"stamp_ns": now, "x_m": 666.0, "y_m": 0.0,
                                     "theta_rad": 0.0}).encode())  # fmt: skip
                time.sleep(0.05)
                got.extend(_drain(op_sub))
                return bool(got) and store.accepted["input/goal"] >= 3

            assert wait_for(exchange, timeout_s=20.0)
            intruder_got = [s for s in _drain(in_sub) if str(s.key_expr) != goal_key]
            goals_at_car = [json.loads(s.payload.to_bytes())["x_m"] for s in _drain(car_goals)]
        finally:
            for sub in (op_sub, in_sub, car_goals):
                sub.undeclare()
            good.undeclare()
            evil.undeclare()
            pub.close()
            inputs.close()

    # the operator receives the telemetry, the intruder none of it (only its own local puts)
    assert str(got[0].key_expr) == "amdrive/car1/safety/event"
    assert intruder_got == []
    # only the perception stack's goals reach the car
    assert goals_at_car and set(goals_at_car) == {1.0}
    latest = store.latest("input/goal")
    assert latest is not None and latest.message.x_m == 1.0  # type: ignore[attr-defined]


def test_a_client_without_a_certificate_cannot_connect(pki: Path) -> None:
    port = free_port()
    car_cfg = ZenohConfig(listen=(f"tls/127.0.0.1:{port}",), config_file=str(pki / "car.json5"))
    with open_session(car_cfg), pytest.raises(TelemetryError):
        _client(pki, None, port)
