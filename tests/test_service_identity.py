"""memscal.service.identity: a reply verifies only with its own nonce, key expression and
payload, under the prefix of the instance that signed it, with a key of the trust list."""

from __future__ import annotations

import json
import os
from hashlib import sha256

import pytest

from memscal.errors import MemscalError
from memscal.service.identity import InstanceKey, TrustList


def test_a_signature_binds_nonce_key_payload_and_instance(tmp_path):
    real = InstanceKey.load_or_create(tmp_path / "real.pem")
    other = InstanceKey.load_or_create(tmp_path / "other.pem")
    assert oct(os.stat(tmp_path / "real.pem").st_mode & 0o777) == "0o600"
    assert InstanceKey.load_or_create(tmp_path / "real.pem").public_b64 == real.public_b64
    trust = TrustList(tmp_path / "trust.json")
    assert trust.add("svc-a", real.public_b64) and not trust.add("svc-a", real.public_b64)
    key, payload = "memscal/v1/svc-a/unit/U1/latest", b'{"job": "j1"}'
    digest = sha256(payload).digest()
    att = real.attachment("svc-a", "n1", key, digest)
    assert trust.verify(att, "n1", key, payload) == "svc-a"
    assert trust.verify(att, "n2", key, payload) is None                  # replayed
    assert trust.verify(att, "n1", key, payload + b" ") is None           # altered
    assert trust.verify(att, "n1", "memscal/v1/svc-a/unit/U2/latest", payload) is None
    def verifies(signer, instance):
        return trust.verify(signer.attachment(instance, "n1", key, digest), "n1", key, payload)

    assert verifies(other, "svc-a") is None                          # another key
    assert verifies(real, "svc-b") is None                           # not trusted
    trust.add("svc-b", real.public_b64)
    assert verifies(real, "svc-b") is None                           # outside its prefix
    for junk in (None, b"", b"[]", b'{"instance": "svc-a"}', b'{"instance": 1, "sig": 2}',
                 json.dumps({"instance": "svc-a", "sig": "!!"}).encode()):
        assert trust.verify(junk, "n1", key, payload) is None
    assert TrustList(tmp_path / "trust.json").instances == {"svc-a": real.public_b64,
                                                            "svc-b": real.public_b64}
    assert trust.remove("svc-b") and not trust.remove("svc-b")


def test_bad_trust_lists_and_keys_are_named(tmp_path):
    bad = tmp_path / "trust.json"
    bad.write_text('{"instances": ["a"]}')
    with pytest.raises(MemscalError, match="not a memscal trust list"):
        TrustList(bad)
    with pytest.raises(MemscalError, match="not a base64 Ed25519 public key"):
        TrustList(tmp_path / "new.json").add("svc", "xyz")
    (tmp_path / "k.pem").write_text("not a key")
    with pytest.raises(MemscalError, match="not a readable unencrypted PEM"):
        InstanceKey.load_or_create(tmp_path / "k.pem")


def _ca_and_client(tmp_path, cn: str):
    """A CA certificate (file) and a client certificate + key it issued (PEM bytes)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)

    def cert(subject, issuer, public, signer, ca: bool):
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
                .public_key(public).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(days=1))
                .not_valid_after(now + datetime.timedelta(days=1))
                .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
                .sign(signer, hashes.SHA256()))

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(
        ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "test CA")])
    ca = cert(ca_name, ca_name, ca_key.public_key(), ca_key, True)
    client = cert(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]), ca_name,
                  key.public_key(), ca_key, False)
    (tmp_path / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    return client.public_bytes(serialization.Encoding.PEM), key


def test_a_signed_query_names_its_certificate_once_per_nonce(tmp_path):
    import time

    from memscal.service.identity import ClientIdentity, RequestVerifier

    pem, key = _ca_and_client(tmp_path, "laptop")
    me = ClientIdentity(pem, key)
    verifier = RequestVerifier(tmp_path / "ca.pem")
    key_expr, payload = "memscal/v1/*/job/j1/cancel", b""
    att = me.fields("n1", key_expr, payload)
    now = time.time()
    assert verifier.common_name(att, "n1", key_expr, payload, now) == "laptop"
    assert verifier.common_name(att, "n1", key_expr, payload, now) is None   # replayed
    att2 = me.fields("n2", key_expr, payload)
    assert verifier.common_name(att2, "n2", "memscal/v1/*/job/j2/cancel", payload,
                                now) is None                                 # another key
    assert verifier.common_name(att2, "n2", key_expr, payload, now + 400.0) is None  # late
    assert verifier.common_name(att2, "n2", key_expr, payload, now) == "laptop"
    # after twice the allowed skew a nonce is forgotten, and its old time is refused anyway
    att3 = me.fields("n3", key_expr, payload)
    assert verifier.common_name(att3, "n3", key_expr, payload, now + 2000.0) is None
    (tmp_path / "other").mkdir()
    other_pem, other_key = _ca_and_client(tmp_path / "other", "mallory")   # another CA
    assert RequestVerifier(tmp_path / "ca.pem").common_name(
        ClientIdentity(other_pem, other_key).fields("n4", key_expr, payload), "n4",
        key_expr, payload, now) is None
