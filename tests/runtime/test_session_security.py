"""Multi-machine security on loopback: TLS links, per-role user/password, and the robot-command ACL.

A Python Zenoh session in router mode stands in for ``zenohd``; the nodes are clients of it.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from metadp_deploy.runtime.session import SessionConfig, TlsFiles, free_port, open_session, robot_command_acl

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")

NS = "metadp"
USERS = {"controller": "c-secret", "policy": "p-secret", "driver": "d-secret"}


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=metadp-test-ca",
        cwd=d,
    )
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "router.key",
        "-out",
        "router.csr",
        "-subj",
        "/CN=localhost",
        cwd=d,
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "router.pem",
        "-days",
        "2",
        "-extfile",
        "san.ext",
        cwd=d,
    )
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    return d


def _client(port: int, pki: Path, user: str, password: str) -> object:
    cfg = SessionConfig.client(
        f"tls/127.0.0.1:{port}",
        tls=TlsFiles(root_ca=pki / "ca.pem"),
        user=user,
        password=password,
        connect_timeout_ms=2000,
    )
    return open_session(cfg)


def test_tls_auth_and_acl_only_controller_publishes_robot_commands(pki: Path) -> None:
    port = free_port()
    router_cfg = SessionConfig.router(
        f"tls/127.0.0.1:{port}",
        tls=TlsFiles(root_ca=pki / "ca.pem", certificate=pki / "router.pem", private_key=pki / "router.key"),
        credentials_file=pki / "users.txt",
        access_control=robot_command_acl(NS),
    )
    router = open_session(router_cfg)
    sessions: list[object] = []
    try:
        driver = _client(port, pki, "driver", USERS["driver"])
        sessions.append(driver)
        controller = _client(port, pki, "controller", USERS["controller"])
        sessions.append(controller)
        policy = _client(port, pki, "policy", USERS["policy"])
        sessions.append(policy)
        got: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def on_sample(sample: object) -> None:
            with lock:
                got.append((str(sample.key_expr), sample.payload.to_bytes()))  # type: ignore[attr-defined]

        driver.declare_subscriber(f"{NS}/**", on_sample)  # type: ignore[attr-defined]
        time.sleep(0.5)
        controller.put(f"{NS}/robot/cmd/target", b"from-controller")  # type: ignore[attr-defined]
        policy.put(f"{NS}/robot/cmd/target", b"from-policy")  # type: ignore[attr-defined]
        policy.put(f"{NS}/policy/info", b"policy-other-key")  # type: ignore[attr-defined]
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            with lock:
                if len(got) >= 2:
                    break
            time.sleep(0.02)
        time.sleep(0.3)  # give a wrongly allowed message time to arrive
        with lock:
            payloads = {p for _, p in got}
        assert b"from-controller" in payloads
        assert b"policy-other-key" in payloads
        assert b"from-policy" not in payloads, "the ACL let the policy publish a robot command"
    finally:
        for s in reversed(sessions):
            s.close()  # type: ignore[attr-defined]
        router.close()


def test_wrong_password_is_refused(pki: Path) -> None:
    port = free_port()
    router = open_session(
        SessionConfig.router(
            f"tls/127.0.0.1:{port}",
            tls=TlsFiles(
                root_ca=pki / "ca.pem", certificate=pki / "router.pem", private_key=pki / "router.key"
            ),
            credentials_file=pki / "users.txt",
        )
    )
    try:
        with pytest.raises(Exception, match=r"(?i)unable|fail|connect|refus"):
            _client(port, pki, "policy", "wrong-password")
    finally:
        router.close()


def test_plain_tcp_client_cannot_reach_a_tls_router(pki: Path) -> None:
    port = free_port()
    router = open_session(
        SessionConfig.router(
            f"tls/127.0.0.1:{port}",
            tls=TlsFiles(
                root_ca=pki / "ca.pem", certificate=pki / "router.pem", private_key=pki / "router.key"
            ),
        )
    )
    try:
        with pytest.raises(Exception, match=r"(?i)unable|fail|connect|refus"):
            open_session(SessionConfig.client(f"tcp/127.0.0.1:{port}", connect_timeout_ms=1000))
    finally:
        router.close()


def test_config_is_isolated_and_validated() -> None:
    cfg = SessionConfig.loopback(7447, listen=True).to_json5()
    assert cfg["scouting/multicast/enabled"] is False
    assert cfg["scouting/gossip/enabled"] is False
    assert cfg["listen/endpoints"] == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ValueError, match="endpoint"):
        SessionConfig(listen=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="connect"):
        SessionConfig(mode="client")
    with pytest.raises(ValueError, match="user/password"):
        SessionConfig.client("tcp/127.0.0.1:7447", user="x")
