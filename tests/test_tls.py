"""TLS with mutual authentication: a throw-away CA and certificates made by ``openssl``
(``meshguard credentials init --tls``), a router on ``tls/127.0.0.1:PORT``, real clients."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from meshguard.common.transport import credentials
from meshguard.common.transport.zenoh_config import Tls, client_config
from meshguard.common.wire import keys
from meshguard.services.cli import build_parser
from tests.closed_loop import Recorder, wait_for
from tests.conftest import Spawn, free_port
from tests.test_access_control import (
    POLICY,
    RIG,
    Bus,
    Heard,
    control_publisher,
    forged_reaches,
    put_until_heard,
)

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="openssl is not installed: no throw-away certificates")


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("tls") / "creds"
    credentials.init(directory, tls=True)
    return directory


@pytest.fixture
def bus(creds: Path) -> Iterator[Bus]:
    with ExitStack() as stack:
        yield Bus(creds, stack)


@pytest.fixture
def tls_endpoint(bus: Bus) -> str:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    bus.router([endpoint])
    return endpoint


def test_init_makes_a_ca_and_certificates_it_signed(creds: Path) -> None:
    names = [f"{i}-cert.pem" for i in ("router", *credentials.CLIENT_IDENTITIES)]
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(creds / credentials.CA_FILE),
                             *(str(creds / n) for n in names)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    text = subprocess.run(["openssl", "x509", "-noout", "-subject", "-ext", "subjectAltName",
                           "-in", str(creds / "router-cert.pem")], capture_output=True,
                          text=True, check=True).stdout
    assert "CN = router" in text and "DNS:localhost" in text and "IP Address:127.0.0.1" in text
    entry = json.loads((creds / "allocator.json").read_text())
    assert entry["certificate"] == "allocator-cert.pem"
    assert all((creds / n).stat().st_mode & 0o777 == 0o600 for n in names)


def test_round_trip_over_tls(bus: Bus, tls_endpoint: str) -> None:
    publisher = control_publisher(bus.open("allocator", tls_endpoint),
                                  keys.topic(RIG, "actuator/drive"))
    heard = Heard()
    bus.open("sensor", tls_endpoint).declare_subscriber(keys.topic(RIG, "actuator/drive"),
                                                        heard)
    put_until_heard(publisher, heard, b"drive")


def test_access_control_holds_over_tls(bus: Bus, tls_endpoint: str) -> None:
    assert not forged_reaches(bus, keys.topic(RIG, "control/command"), forger="viewer",
                              legit="controller", receiver="allocator",
                              forger_at=tls_endpoint, receiver_at=tls_endpoint)


def test_no_session_without_a_certificate_from_the_ca(creds: Path, tls_endpoint: str,
                                                      tmp_path: Path) -> None:
    viewer = credentials.load_identity(creds, "viewer")
    ca = creds / credentials.CA_FILE
    other = tmp_path / "other"
    credentials.init(other, tls=True)  # another CA: its certificates mean nothing here
    attempts = {
        "no client certificate": Tls(root_ca=ca),
        "a certificate of another CA": Tls(root_ca=ca, certificate=other / "viewer-cert.pem",
                                           private_key=other / "viewer-key.pem", mutual=True),
        "not trusting the router's CA": Tls(root_ca=other / credentials.CA_FILE,
                                            certificate=creds / "viewer-cert.pem",
                                            private_key=creds / "viewer-key.pem", mutual=True),
    }
    for why, tls in attempts.items():
        conf = client_config(tls_endpoint, user=viewer.user, password=viewer.password, tls=tls,
                             connect_timeout_ms=2000)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf)
            pytest.fail(f"connected with {why}")
    # the positive control: the same client with its own certificate connects
    zenoh.open(credentials.client_config_for(creds, "viewer", tls_endpoint,
                                             connect_timeout_ms=5000)).close()


def test_a_tls_endpoint_needs_the_certificate_files(creds: Path, tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    credentials.init(plain)
    with pytest.raises(credentials.CredentialsError, match="names no certificate"):
        credentials.client_config_for(plain, "echo", "tls/127.0.0.1:7447")
    with pytest.raises(credentials.CredentialsError, match=str(plain / "ca.pem")):
        credentials.router_config_for(plain, config_file=POLICY, listen=["tls/127.0.0.1:7447"])


def test_a_router_reached_by_a_name_outside_its_certificate_is_refused(tmp_path: Path) -> None:
    """The router's certificate names the hosts clients reach it by (``--tls-host``); any
    other name is refused, the listed one accepted."""
    creds = tmp_path / "creds"
    credentials.init(creds, tls=True, hosts=["localhost"])
    port = free_port()
    with ExitStack() as stack:
        Bus(creds, stack).router([f"tls/127.0.0.1:{port}"])
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(credentials.client_config_for(creds, "viewer", f"tls/127.0.0.1:{port}",
                                                     connect_timeout_ms=2000))
        zenoh.open(credentials.client_config_for(creds, "viewer", f"tls/localhost:{port}",
                                                 connect_timeout_ms=5000)).close()


def services_take_credentials() -> bool:
    """Whether ``meshguard run SERVICE`` has ``--credentials`` (the per-service wiring)."""
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            build_parser().parse_args(["run", "allocator", "--credentials", "DIR"])
        except SystemExit:
            return False
    return True


@pytest.mark.skipif(not services_take_credentials(),
                    reason="the services take no --credentials yet (their wiring is pending)")
def test_the_closed_loop_converges_over_tls(bus: Bus, creds: Path, spawn: Spawn,
                                            tmp_path: Path) -> None:
    """Allocator, controller and a lockstep plant as processes, each a mutual-TLS client of a
    router with access control: the adaptive loop converges to ΔF = αF as on plain TCP."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    bus.router([endpoint])
    recorder = Recorder(bus.open("viewer", endpoint))
    common = ("--router", endpoint, "--credentials", str(creds))
    spawn("run", "allocator", *common)
    spawn("run", "controller", *common)
    spawn("run", "plant", *common, "--lockstep", "--speed", "0", "--revs", "40")
    record = wait_for(lambda r: 39 in r.controller, 120, recorder)
    assert record.force_amplitude(39, 16) == pytest.approx(0.2 * 500.0, rel=0.01)  # αF
    assert record.drives, "the plant's drives came through the router"


def test_init_refuses_a_host_name_that_is_no_host_name(tmp_path: Path) -> None:
    for bad in ("bench-pc\nsubjectAltName=DNS:evil", "a,DNS:evil", ""):
        with pytest.raises(credentials.CredentialsError, match="expected a host name"):
            credentials.init(tmp_path / "x", tls=True, hosts=[bad])
    assert not list((tmp_path / "x").glob("*.pem"))
