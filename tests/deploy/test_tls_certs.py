"""deploy/tls/make-dev-certs.sh: what it makes, checked with openssl itself."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from deploy_files import DEV_CERT_DRONES, DEV_CERTS, REPO, find_tool, run_tool

pytestmark = pytest.mark.integration

SERVERS = ("nginx", "zenohd")
CLIENTS = ("zenohd", *(f"{role}-{d}" for d in DEV_CERT_DRONES for role in ("edge", "drone")))


def _openssl(*args: str) -> str:
    openssl = find_tool("openssl")
    assert openssl
    result = run_tool([openssl, *args])
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def test_the_script_makes_the_ca_and_every_certificate(dev_certs: Path) -> None:
    names = {"ca", *SERVERS, *CLIENTS}
    expected = {f"{n}.{ext}" for n in names for ext in ("crt", "key")}
    assert {p.name for p in dev_certs.iterdir()} == expected  # no CSR, serial or extfile left
    assert stat.S_IMODE(dev_certs.stat().st_mode) == 0o700
    assert stat.S_IMODE((dev_certs / "ca.key").stat().st_mode) == 0o600


@pytest.mark.parametrize(
    ("name", "purpose"),
    [(n, "sslserver") for n in SERVERS] + [(n, "sslclient") for n in CLIENTS],
)
def test_each_certificate_verifies_against_the_ca_for_its_use(
    dev_certs: Path, name: str, purpose: str
) -> None:
    ca, cert = str(dev_certs / "ca.crt"), str(dev_certs / f"{name}.crt")
    assert _openssl("verify", "-CAfile", ca, "-purpose", purpose, cert).strip().endswith(": OK")
    subject = _openssl("x509", "-in", cert, "-noout", "-subject", "-nameopt", "RFC2253")
    assert subject.strip() == f"subject=CN={name}"
    # The key is the certificate's: their public keys are one.
    public = _openssl("x509", "-in", cert, "-noout", "-pubkey")
    assert _openssl("pkey", "-in", str(dev_certs / f"{name}.key"), "-pubout") == public


def test_client_certificates_are_not_server_certificates(dev_certs: Path) -> None:
    """An edge's certificate cannot pose as the router or the load balancer."""
    openssl = find_tool("openssl")
    assert openssl
    ca = str(dev_certs / "ca.crt")
    result = run_tool(
        [openssl, "verify", "-CAfile", ca, "-purpose", "sslserver", str(dev_certs / "edge-d1.crt")]
    )
    assert result.returncode != 0


def test_server_names_and_a_rerun_keeps_the_ca(tmp_path: Path) -> None:
    out = tmp_path / "dev"
    first = run_tool([str(DEV_CERTS), "--out", str(out), "--drone", "d7"])
    assert first.returncode == 0, first.stderr
    ca = (out / "ca.crt").read_bytes()
    again = run_tool([str(DEV_CERTS), "--out", str(out), "--host", "lb.example"])
    assert again.returncode == 0, again.stderr
    assert (out / "ca.crt").read_bytes() == ca, "a rerun must keep the CA the devices trust"
    assert (out / "edge-d7.crt").exists() and (out / "edge-d2.crt").exists()
    names = _openssl("x509", "-in", str(out / "nginx.crt"), "-noout", "-ext", "subjectAltName")
    for name in ("DNS:localhost", "DNS:nginx", "IP Address:127.0.0.1", "DNS:lb.example"):
        assert name in names
    names = _openssl("x509", "-in", str(out / "zenohd.crt"), "-noout", "-ext", "subjectAltName")
    assert "DNS:zenohd" in names


@pytest.mark.parametrize("drone", ["a/b", "d*", ""])
def test_the_script_refuses_a_bad_drone_id(tmp_path: Path, drone: str) -> None:
    result = run_tool([str(DEV_CERTS), "--out", str(tmp_path / "x"), "--drone", drone])
    assert result.returncode == 2 and "bad drone id" in result.stderr
    assert not (tmp_path / "x").exists()


def test_git_ignores_the_generated_keys_and_secrets() -> None:
    git = find_tool("git")
    if git is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    paths = ["deploy/tls/dev/edge-d1.key", "deploy/tls/dev/ca.key", "deploy/.env"]
    paths.append("deploy/secrets/edge-d1.key")
    result = run_tool([git, "-C", str(REPO), "check-ignore", "--no-index", *paths])
    assert result.stdout.split() == paths
    # And nothing tracked under deploy/ is a private key.
    tracked = run_tool([git, "-C", str(REPO), "ls-files", "deploy"]).stdout.split()
    assert tracked
    for path in tracked:
        assert "PRIVATE KEY" not in (REPO / path).read_text(errors="replace"), path
