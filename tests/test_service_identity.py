"""memscal.service.identity: a reply verifies only with its own nonce, key expression and
payload, under the prefix of the instance that signed it, with a key of the trust list."""

from __future__ import annotations

import json
import os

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
    att = real.attachment("svc-a", "n1", key, payload)
    assert trust.verify(att, "n1", key, payload) == "svc-a"
    assert trust.verify(att, "n2", key, payload) is None                  # replayed
    assert trust.verify(att, "n1", key, payload + b" ") is None           # altered
    assert trust.verify(att, "n1", "memscal/v1/svc-a/unit/U2/latest", payload) is None
    assert trust.verify(other.attachment("svc-a", "n1", key, payload), "n1", key,
                        payload) is None                                 # another key
    assert trust.verify(real.attachment("svc-b", "n1", key, payload), "n1", key,
                        payload) is None                                 # not trusted
    trust.add("svc-b", real.public_b64)
    assert trust.verify(real.attachment("svc-b", "n1", key, payload), "n1", key,
                        payload) is None                                 # outside its prefix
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
