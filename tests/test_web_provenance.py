"""Provenance of the browser path: a package signed with its owner's consent record
(framework/inference/web/provenance.py) and MACed code packets bound to that identity
(framework/inference/web/packets.py); forged, re-signed and replayed inputs are refused."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from framework.core.errors import InputError
from tests.web_avatar import web_baked  # noqa: F401  (the session fixture)

CLIP = __file__  # any file stands for the source clip: its digest is what is recorded


@pytest.fixture(scope="module")
def signed(web_baked, tmp_path_factory):  # noqa: F811
    from framework.rendering.avatar import load_avatar
    from framework.inference.web.package import build_package, write_package
    from framework.inference.web.provenance import consent_record, load_or_create_key

    root = tmp_path_factory.mktemp("signed")
    key, made = load_or_create_key(root / "alice.key")
    assert made and oct((root / "alice.key").stat().st_mode & 0o777) == "0o600"
    assert load_or_create_key(root / "alice.key")[0].private_bytes_raw() == key.private_bytes_raw()
    manifest, arrays = build_package(load_avatar(web_baked))
    write_package({**manifest, "consent": consent_record(key, "Alice", CLIP)}, arrays,
                  root / "alice", key.sign)
    return root, key, manifest, arrays


def test_a_signed_package_verifies_with_its_consent_record(signed):
    from framework.inference.web.provenance import file_sha256, public_hex, verify_package

    root, key, _, _ = signed
    _, record = verify_package(root / "alice", expected_key=public_hex(key))
    assert record["who"] == "Alice" and record["source_sha256"] == file_sha256(CLIP)
    assert record["public_key"] == public_hex(key) and record["when"].endswith("+00:00")


def test_a_package_signed_by_another_key_is_refused(signed, tmp_path):
    from framework.inference.web.package import write_package
    from framework.inference.web.provenance import consent_record, public_hex, verify_package

    root, alice, manifest, arrays = signed
    mallory = Ed25519PrivateKey.generate()
    # Mallory's own record and signature: valid in itself, but not the participant's key
    write_package({**manifest, "consent": consent_record(mallory, "Alice", CLIP)}, arrays,
                  tmp_path / "resigned", mallory.sign)
    verify_package(tmp_path / "resigned")
    with pytest.raises(InputError, match="signed by key .*not by the participant's key"):
        verify_package(tmp_path / "resigned", expected_key=public_hex(alice))
    # Alice's record, Mallory's signature: does not verify at all
    write_package({**manifest, "consent": consent_record(alice, "Alice", CLIP)}, arrays,
                  tmp_path / "forged", mallory.sign)
    with pytest.raises(InputError, match="signature does not verify with the key of 'Alice'"):
        verify_package(tmp_path / "forged")


def test_an_altered_or_unsigned_package_is_refused(signed, tmp_path):
    from framework.inference.web.provenance import verify_package

    root = signed[0]
    altered = shutil.copytree(root / "alice", tmp_path / "altered")
    manifest = json.loads((altered / "manifest.json").read_text())
    manifest["consent"]["who"] = "Bob"
    (altered / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    with pytest.raises(InputError, match="does not verify with the key of 'Bob'"):
        verify_package(altered)
    (altered / "manifest.sig").unlink()
    with pytest.raises(InputError, match="no manifest.sig: refused"):
        verify_package(altered)


def _packet(frame, code_dim=16, participant=2):
    from framework.inference.web.packets import CodePacket

    rng = np.random.default_rng(frame)
    return CodePacket(participant, frame, 1000.0 + frame * 33.3, tuple(rng.normal(size=6)),
                      rng.normal(size=code_dim).astype(np.float32))


@pytest.mark.parametrize("code_dim, size", [(16, 88), (52, 160)])
def test_code_packets_round_trip_within_the_budget(code_dim, size):
    from framework.inference.web.packets import MAX_PACKET, decode, encode, new_call_key

    key = new_call_key()
    packet = _packet(7, code_dim)
    data = encode(packet, key, "call-1")
    assert len(data) == size <= MAX_PACKET
    back = decode(data, key, "call-1")
    assert (back.frame, back.participant) == (7, 2) and back.time_ms == packet.time_ms
    np.testing.assert_allclose(back.pose, packet.pose, rtol=1e-6)
    np.testing.assert_allclose(back.code, packet.code, rtol=1e-3, atol=1e-3)  # float16


def test_forged_replayed_and_late_packets():
    from framework.inference.web.packets import CodeStream, encode, new_call_key

    key = new_call_key()
    stream = CodeStream(key, "call-1")
    first, second = encode(_packet(1), key, "call-1"), encode(_packet(3), key, "call-1")
    assert stream.receive(first) == stream.receive(second) == "accepted"
    forged = bytearray(encode(_packet(4), key, "call-1"))
    forged[30] ^= 1  # one bit of the pose
    assert stream.receive(bytes(forged)) == "forged"
    assert stream.receive(encode(_packet(5), new_call_key(), "call-1")) == "forged"  # not her key
    assert stream.receive(encode(_packet(6), key, "call-2")) == "forged"  # another call's
    assert stream.receive(second) == "replayed"
    assert stream.receive(encode(_packet(2), key, "call-1")) == "late"
    assert stream.last.frame == 3  # the last code is held
    assert stream.counts == {"accepted": 2, "late": 1, "replayed": 1, "forged": 3}
    assert "forged (its tag does not verify" in stream.refusals[0]
    assert "replayed (frame 3 was already received)" in stream.refusals[-1]


def test_a_call_key_is_bound_to_the_package_owner():
    from framework.inference.web.packets import check_grant, grant_message, new_call_key
    from framework.inference.web.provenance import public_hex

    alice, mallory = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    key = new_call_key()
    check_grant(public_hex(alice), "call-1", "alice", key,
                alice.sign(grant_message("call-1", "alice", key)))
    with pytest.raises(InputError, match="grant is not signed by the key of their avatar"):
        check_grant(public_hex(alice), "call-1", "alice", key,
                    mallory.sign(grant_message("call-1", "alice", key)))
    with pytest.raises(InputError, match="grant is not signed"):  # a grant for another call
        check_grant(public_hex(alice), "call-2", "alice", key,
                    alice.sign(grant_message("call-1", "alice", key)))
