"""Who answered: instances sign their answers, clients accept only instances they trust.

An onboard computer installs whatever coefficients ``fetch`` returns, so a client must know
that an answer came from a real instance, not from any session that declared the right key
expression. Each instance holds an Ed25519 key (``<data>/identity.pem``, created at its
first start with mode 0600, or the service configuration's ``identity_key``, a key the
operator issued). A client sends a fresh random nonce with every query (the query's
attachment, ``{"nonce"}``); the instance signs

    b"memscal/v1 reply" NUL nonce NUL reply key expression NUL SHA-256(payload)

and sends ``{"instance", "sig"}`` as the reply's attachment. Progress publications are signed
the same way with an empty nonce (a replayed progress sample of the same job changes
nothing: the final state is always read by a signed status query). Error replies are not
signed: an unsigned error only ever makes a request fail.

A client accepts a reply only where the instance it names is in its trust list with the key
that verifies the signature, and the reply's key lies under that instance's prefix. The
trust list is a JSON file ``{"instances": {"<instance id>": "<base64 Ed25519 public key>"}}``:
``$MEMSCAL_TRUST``, else ``~/.config/memscal/trust.json``. ``memscal serve`` adds its own key
to the trust list of the user running it (the services of one's own host are trusted);
``memscal trust add ID KEY`` adds another host's (its log prints the key at start).

Who asks: a client whose Zenoh session presents a TLS certificate (deploy/) signs each
query with that certificate's key (``{"t", "cert", "csig"}`` beside the nonce; the message
``"memscal/v1 request" NUL nonce NUL t NUL query key NUL SHA-256(payload)``). A service with
``roles`` checks the certificate against its CA, the signature, the time (within
MAX_REQUEST_SKEW_S) and the nonce (never twice), and takes the certificate's common name as
the requester: its role decides what it may ask, its name owns the jobs it submits.

Public names: InstanceKey, TrustList, default_trust_path, reply_message, NONCE_BYTES,
ClientIdentity, RequestVerifier, request_message, MAX_REQUEST_SKEW_S.
"""

from __future__ import annotations

import base64
import collections
import functools
import hashlib
import json
import os
import threading
import time
from pathlib import Path

from memscal.errors import MemscalError

NONCE_BYTES = 16
_DOMAIN = b"memscal/v1 reply"


def reply_message(nonce: str, key_expr: str, payload_sha256: bytes) -> bytes:
    """The bytes an instance signs for one reply (or, with nonce "", one publication):
    ``payload_sha256`` is the SHA-256 digest of the payload (a cached answer keeps it)."""
    return b"\0".join([_DOMAIN, nonce.encode(), key_expr.encode(), payload_sha256])


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


class InstanceKey:
    """An instance's Ed25519 signing key."""

    def __init__(self, private_key):
        self._key = private_key

    @classmethod
    def load_or_create(cls, path: str | os.PathLike) -> InstanceKey:
        """The PEM (PKCS#8) key at path, created (mode 0600) if the file does not exist."""
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        path = Path(path)
        if not path.exists():
            key = Ed25519PrivateKey.generate()
            pem = key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as fh:
                fh.write(pem)
                fh.flush()
                os.fsync(fh.fileno())
            return cls(key)
        try:
            key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise MemscalError(f"{path}: not a readable unencrypted PEM private key "
                               f"({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise MemscalError(f"{path}: the instance identity must be an Ed25519 key")
        return cls(key)

    @property
    def public_b64(self) -> str:
        from cryptography.hazmat.primitives import serialization

        return _b64(self._key.public_key().public_bytes(serialization.Encoding.Raw,
                                                        serialization.PublicFormat.Raw))

    def sign(self, message: bytes) -> str:
        return _b64(self._key.sign(message))

    def attachment(self, instance: str, nonce: str, key_expr: str,
                   payload_sha256: bytes) -> bytes:
        """The reply attachment ``{"instance", "sig"}`` for one reply, given the SHA-256
        digest of its payload."""
        return json.dumps({"instance": instance, "sig": self.sign(
            reply_message(nonce, key_expr, payload_sha256))}).encode()


def default_trust_path() -> Path:
    """``$MEMSCAL_TRUST``, else ``~/.config/memscal/trust.json``."""
    env = os.environ.get("MEMSCAL_TRUST")
    return Path(env) if env else Path.home() / ".config" / "memscal" / "trust.json"


class TrustList:
    """Instance ids and their public keys (see the module docstring)."""

    def __init__(self, path: str | os.PathLike | None = None):
        self.path = Path(path) if path is not None else default_trust_path()
        self.instances: dict[str, str] = {}
        self._read()

    def _read(self) -> None:
        if self.path.exists():
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
                inst = doc["instances"]
                if not isinstance(inst, dict) or not all(
                        isinstance(k, str) and isinstance(v, str) for k, v in inst.items()):
                    raise ValueError("instances must map ids to base64 keys")
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise MemscalError(f"{self.path}: not a memscal trust list ({exc})") from None
            self.instances = dict(inst)

    def add(self, instance: str, public_b64: str) -> bool:
        """Trust instance with this key (written at once, atomically); False if it was."""
        _public_key(public_b64)            # refuse a malformed key before writing it

        def edit(instances: dict) -> bool:
            if instances.get(instance) == public_b64:
                return False
            instances[instance] = public_b64
            return True

        return self._change(edit)

    def remove(self, instance: str) -> bool:
        return self._change(lambda instances: instances.pop(instance, None) is not None)

    def _change(self, edit) -> bool:
        """Re-read, edit (returns True if it changed the map) and write, under a lock:
        services of one user starting together each add their own key."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self._read()
            if not edit(self.instances):
                return False
            tmp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"instances": self.instances}, indent=1,
                                      sort_keys=True))
            os.replace(tmp, self.path)
        return True

    def verify(self, attachment: bytes | None, nonce: str, key_expr: str,
               payload: bytes) -> str | None:
        """The instance id whose signature in ``attachment`` verifies this reply, or None
        (no or malformed attachment, an instance not trusted, a key outside its prefix, a
        signature that does not verify)."""
        from cryptography.exceptions import InvalidSignature

        try:
            att = json.loads(attachment) if attachment else None
            instance, sig = att["instance"], base64.b64decode(att["sig"], validate=True)
        except (ValueError, KeyError, TypeError):
            return None
        public = self.instances.get(instance) if isinstance(instance, str) else None
        if public is None or not key_expr.startswith(f"memscal/v1/{instance}/"):
            return None
        try:
            _public_key(public).verify(sig, reply_message(nonce, key_expr,
                                                          hashlib.sha256(payload).digest()))
        except (InvalidSignature, MemscalError):
            return None
        return instance


@functools.lru_cache(maxsize=256)
def _public_key(public_b64: str):
    """The key object of a base64 public key (cached: one per trusted instance)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        return Ed25519PublicKey.from_public_bytes(base64.b64decode(public_b64, validate=True))
    except (ValueError, TypeError):
        raise MemscalError(f"not a base64 Ed25519 public key: {public_b64!r}") from None


# ---------------------------------------------------------------------------- who asks
_REQUEST_DOMAIN = b"memscal/v1 request"
#: A signed request older or newer than this (s) against the service's clock is refused.
MAX_REQUEST_SKEW_S = 300.0


def request_message(nonce: str, t: float, key_expr: str, payload: bytes) -> bytes:
    """The bytes a client signs for one query."""
    return b"\0".join([_REQUEST_DOMAIN, nonce.encode(), repr(float(t)).encode(),
                       key_expr.encode(), hashlib.sha256(payload).digest()])


def _tls_paths(zenoh_file: str | os.PathLike | None, *names: str) -> list[str | None]:
    """Paths under transport/link/tls of a Zenoh JSON5 file (None where unset)."""
    if not zenoh_file:
        return [None] * len(names)
    import zenoh

    cfg = zenoh.Config.from_file(str(zenoh_file))
    return [json.loads(cfg.get_json(f"transport/link/tls/{n}")) for n in names]


class ClientIdentity:
    """A client's certificate (the one its Zenoh TLS session presents) and key, signing its
    queries so that the service knows who asks (the certificate's common name)."""

    def __init__(self, cert_pem: bytes, private_key):
        self.cert_pem = cert_pem.decode()
        self._key = private_key

    @classmethod
    def from_zenoh_config(cls, zenoh_file: str | os.PathLike | None) -> ClientIdentity | None:
        """The connect_certificate / connect_private_key of a Zenoh file, or None."""
        cert, key = _tls_paths(zenoh_file, "connect_certificate", "connect_private_key")
        if not (cert and key):
            return None
        from cryptography.hazmat.primitives import serialization

        try:
            return cls(Path(cert).read_bytes(),
                       serialization.load_pem_private_key(Path(key).read_bytes(), None))
        except (OSError, ValueError, TypeError) as exc:
            raise MemscalError(f"{zenoh_file}: cannot load the client certificate {cert} "
                               f"and key {key} ({exc})") from None

    def fields(self, nonce: str, key_expr: str, payload: bytes) -> dict:
        """The attachment fields ``t``, ``cert``, ``csig`` of one query."""
        t = time.time()
        return {"t": t, "cert": self.cert_pem,
                "csig": _b64(_sign_any(self._key, request_message(nonce, t, key_expr,
                                                                  payload)))}


def _sign_any(key, message: bytes) -> bytes:
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec, padding, rsa

    if isinstance(key, rsa.RSAPrivateKey):
        return key.sign(message, padding.PKCS1v15(), hashes.SHA256())
    if isinstance(key, ec.EllipticCurvePrivateKey):
        return key.sign(message, ec.ECDSA(hashes.SHA256()))
    return key.sign(message)                 # Ed25519 / Ed448


def _verify_any(public, sig: bytes, message: bytes) -> None:
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec, padding, rsa

    if isinstance(public, rsa.RSAPublicKey):
        public.verify(sig, message, padding.PKCS1v15(), hashes.SHA256())
    elif isinstance(public, ec.EllipticCurvePublicKey):
        public.verify(sig, message, ec.ECDSA(hashes.SHA256()))
    else:
        public.verify(sig, message)


class RequestVerifier:
    """The service's check of who asks: a certificate issued by its CA (within its validity),
    a signature of the query by that certificate's key, a time within MAX_REQUEST_SKEW_S and
    a nonce not seen before in that window. Yields the certificate's common name."""

    def __init__(self, ca_pem_path: str | os.PathLike):
        from cryptography import x509

        try:
            self.ca = x509.load_pem_x509_certificate(Path(ca_pem_path).read_bytes())
        except (OSError, ValueError) as exc:
            raise MemscalError(f"{ca_pem_path}: not a readable CA certificate ({exc})") \
                from None
        self._seen: set[str] = set()           # nonces of the last 2 MAX_REQUEST_SKEW_S
        self._order: collections.deque[tuple[float, str]] = collections.deque()
        self._issued: dict[str, object] = {}   # certificate PEM -> certificate, checked once
        self._lock = threading.Lock()          # queries are answered on several threads

    @classmethod
    def from_zenoh_config(cls, zenoh_file) -> RequestVerifier | None:
        (ca,) = _tls_paths(zenoh_file, "root_ca_certificate")
        return cls(ca) if ca else None

    def common_name(self, att: dict, nonce: str, key_expr: str, payload: bytes,
                    now: float) -> str | None:
        """The CN of a validly signed query, or None."""
        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.x509.oid import NameOID

        try:
            t = float(att["t"])
            pem = str(att["cert"])
            sig = base64.b64decode(att["csig"], validate=True)
            cert = self._issued.get(pem)
            if cert is None:                     # parsed and checked against the CA once
                cert = x509.load_pem_x509_certificate(pem.encode())
                cert.verify_directly_issued_by(self.ca)
                if len(self._issued) >= 1024:
                    self._issued.clear()
                self._issued[pem] = cert
            if not cert.not_valid_before_utc.timestamp() <= now \
                    <= cert.not_valid_after_utc.timestamp():
                return None
            _verify_any(cert.public_key(), sig, request_message(nonce, t, key_expr, payload))
            names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        except (KeyError, ValueError, TypeError, InvalidSignature):
            return None
        if abs(now - t) > MAX_REQUEST_SKEW_S or not nonce or not names:
            return None
        with self._lock:
            while self._order and now - self._order[0][0] > 2 * MAX_REQUEST_SKEW_S:
                self._seen.discard(self._order.popleft()[1])
            if nonce in self._seen:
                return None                      # a replayed query
            self._seen.add(nonce)
            self._order.append((now, nonce))
        return str(names[0].value)
