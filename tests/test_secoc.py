"""Tests for canconsensus.network.secoc (AES-CMAC, freshness, replay window) and
canconsensus.network.keys (key files)."""

from __future__ import annotations

import logging
import os
import pickle
import random
import stat
from pathlib import Path
from typing import Any

import bitstruct
import pytest
from cantools.autosar.secoc import apply_authenticator, compute_authenticator, verify_authenticator
from cantools.database.can import Message
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics
from cantools.database.can.formats.arxml.secoc_properties import AutosarSecOCProperties
from scipy.stats import binom

from canconsensus.errors import CanConsensusError, KeyFileError, ParameterError
from canconsensus.network import keys as keys_module
from canconsensus.network.keys import (
    KEY_FILE_FORMAT,
    KeyRing,
    generate_keys,
    load_key_file,
    write_key_file,
)
from canconsensus.network.secoc import (
    FreshnessManager,
    FreshnessVerifier,
    MacKey,
    SecocConfig,
    SecocReceiver,
    SecocSender,
    SecocStatus,
    cmac_aes128,
    data_to_authenticate,
    truncate_mac,
)

ACCEPTED = SecocStatus.ACCEPTED
BAD_MAC = SecocStatus.BAD_MAC
STALE = SecocStatus.STALE
FUTURE = SecocStatus.FUTURE
REPLAYED = SecocStatus.REPLAYED

# RFC 4493 section 4, AES-128 key and the four examples.
RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC_MESSAGE = bytes.fromhex(
    "6bc1bee22e409f96e93d7e117393172a"
    "ae2d8a571e03ac9c9eb76fac45af8e51"
    "30c81c46a35ce411e5fbc1191a0a52ef"
    "f69f2445df4f9b17ad2b417be66c3710")
RFC_EXAMPLES = [
    (0, "bb1d6929e95937287fa37d129b756746"),
    (16, "070a16b46b4d4144f79bdd9dd04a287c"),
    (40, "dfa66747de9ae63030ca32611497c827"),
    (64, "51f0bebf7e3b9d92fc49741779363cfe"),
]

KEY_A = bytes(range(16))
KEY_B = bytes(range(16, 32))
PAYLOAD = bytes.fromhex("0123456789abcdef")


def pair(config: SecocConfig | None = None, key: bytes = KEY_A,
         node: str = "follower_1") -> tuple[SecocSender, SecocReceiver]:
    config = config or SecocConfig()
    return SecocSender(config, key, node), SecocReceiver(config, {node: key})


# --- CMAC -------------------------------------------------------------------------------


@pytest.mark.parametrize(("length", "expected"), RFC_EXAMPLES)
def test_cmac_matches_rfc4493(length: int, expected: str) -> None:
    message = RFC_MESSAGE[:length]
    assert cmac_aes128(RFC_KEY, message).hex() == expected
    prepared = MacKey(RFC_KEY)
    # the prepared context is copied, never used up: the same tag every time
    assert prepared.tag(message).hex() == expected
    assert prepared.tag(message).hex() == expected


def test_prepared_key_tags_differ_by_message_and_key() -> None:
    a = MacKey(KEY_A)
    assert a.tag(b"x") != a.tag(b"y")
    assert a.tag(b"x") != MacKey(KEY_B).tag(b"x")


@pytest.mark.parametrize("bad", [b"", bytes(15), bytes(17), bytes(32), "00" * 16])
def test_mac_key_wants_16_bytes(bad: object) -> None:
    with pytest.raises(ValueError, match="16 bytes"):
        MacKey(bad)  # type: ignore[arg-type]


def test_mac_key_hides_the_key() -> None:
    key = MacKey(KEY_A)
    assert KEY_A.hex() not in repr(key)
    with pytest.raises(TypeError, match="does not pickle"):
        pickle.dumps(key)


def test_truncation_keeps_the_most_significant_bits() -> None:
    tag = bytes.fromhex(RFC_EXAMPLES[1][1])  # 070a16b4...
    assert truncate_mac(tag, 128) == int.from_bytes(tag, "big")
    assert truncate_mac(tag, 24) == 0x070A16
    assert truncate_mac(tag, 8) == 0x07
    assert truncate_mac(tag, 12) == 0x070
    assert truncate_mac(tag, 5) == 0x07 >> 3
    assert truncate_mac(tag, 1) == 0
    key = MacKey(RFC_KEY)
    message = RFC_MESSAGE[:16]
    for bits in (1, 7, 16, 24, 33, 64, 127, 128):
        assert key.truncated(message, bits) == truncate_mac(tag, bits)
    for bad in (0, 129):
        with pytest.raises(ValueError, match="bits"):
            truncate_mac(tag, bad)


# --- data to authenticate, against cantools ------------------------------------------------


def test_data_to_authenticate_layout() -> None:
    data = data_to_authenticate(0x1234, b"\xab\xcd", 0x0102)
    assert data == bytes.fromhex("1234" "abcd" "0000000000000102")
    assert data_to_authenticate(0x0001, b"", 7, 32) == bytes.fromhex("0001" "00000007")
    # a length that is not whole bytes: MSB first, zero bits pad the end
    assert data_to_authenticate(0xFFFF, b"\x80", 0xABC, 12) == bytes.fromhex("ffff" "80" "abc0")
    with pytest.raises(ValueError, match="data_id"):
        data_to_authenticate(0x10000, b"", 0)
    with pytest.raises(ValueError, match="freshness"):
        data_to_authenticate(1, b"", 1 << 12, 12)


def secoc_message(config: SecocConfig, data_id: int, payload_length: int) -> Message:
    """A cantools Message carrying the AUTOSAR SecOC properties of ``config``."""
    message = Message(frame_id=data_id & 0x7FF, name="SECURED",
                      length=payload_length + config.trailer_bytes, signals=[])
    specifics = AutosarMessageSpecifics()
    specifics._secoc = AutosarSecOCProperties(
        auth_algorithm_name="AES-CMAC", freshness_algorithm_name="step-counter",
        payload_length=payload_length, data_id=data_id,
        auth_tx_bit_length=config.mac_bits, freshness_bit_length=config.freshness_length,
        freshness_tx_bit_length=config.freshness_bits)
    message.autosar = specifics
    return message


CANTOOLS_CONFIGS = [
    SecocConfig(),
    SecocConfig(mac_bits=20, freshness_bits=6, counter_bits=2, freshness_length=30),
    SecocConfig(mac_bits=128, freshness_bits=16, counter_bits=8, freshness_length=48),
    # 3 trailer bits: 5 of padding (cantools cannot pack a 0-bit freshness field)
    SecocConfig(mac_bits=1, freshness_bits=2, counter_bits=0, freshness_length=12,
                window_steps=1, future_steps=0),
]


@pytest.mark.parametrize("config", CANTOOLS_CONFIGS, ids=repr)
def test_frames_match_cantools_secoc(config: SecocConfig) -> None:
    data_id = 0x1A5
    rng = random.Random(7)
    sender = SecocSender(config, KEY_A)
    for step in (0, 1, 5, 300, 301):
        for _ in range(min(2, 1 << config.counter_bits)):
            payload = rng.randbytes(6)
            frame = sender.secure(data_id, payload, step)
            full = sender.freshness.last
            assert full is not None
            message = secoc_message(config, data_id, len(payload))
            seen: list[bytes] = []

            def authenticator(_msg: Message, data: bytes, _fresh: int,
                              seen: list[bytes] = seen) -> bytes:
                seen.append(data)
                return cmac_aes128(KEY_A, data)

            buffer = payload + bytes(config.trailer_bytes)
            compute_authenticator(buffer, message, authenticator, full)
            assert seen[-1] == data_to_authenticate(data_id, payload, full,
                                                    config.freshness_length)
            assert seen[-1] == bitstruct.pack(
                f"u16r{8 * len(payload)}u{config.freshness_length}", data_id, payload, full)
            assert apply_authenticator(buffer, message, authenticator, full) == frame
            assert verify_authenticator(frame, message, authenticator, full)


# --- configuration ----------------------------------------------------------------------


def test_default_config() -> None:
    config = SecocConfig()
    assert (config.mac_bits, config.freshness_bits, config.counter_bits) == (24, 8, 4)
    assert config.trailer_bits == 32
    assert config.trailer_bytes == 4
    assert config.max_payload(8) == 4
    assert config.max_payload(64) == 60
    assert config.reconstruction_span == (128, 128)
    assert config.truncate_freshness(0x1234) == 0x34
    assert config.max_step == (1 << 60) - 1


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"mac_bits": 0}, "mac_bits"),
    ({"mac_bits": 129}, "mac_bits"),
    ({"mac_bits": 24.0}, "mac_bits"),
    ({"mac_bits": True}, "mac_bits"),
    ({"freshness_bits": -1}, "freshness_bits"),
    ({"freshness_bits": 65}, "freshness_bits"),
    ({"freshness_length": 0}, "freshness_length"),
    ({"freshness_length": 65}, "freshness_length"),
    ({"freshness_length": 16, "freshness_bits": 17}, "freshness_bits"),
    ({"counter_bits": 64}, "counter_bits"),
    ({"counter_bits": 8}, "counter_bits"),  # 8 freshness bits cannot rebuild 8 counter bits
    ({"freshness_bits": 0}, "counter_bits"),
    ({"window_steps": -1}, "window_steps"),
    ({"window_steps": 9}, "window_steps"),  # 9 << 4 > 128
    ({"future_steps": 8}, "future_steps"),  # (8 + 1) << 4 > 128
    ({"freshness_bits": 0, "counter_bits": 0}, "window_steps"),
    ({"freshness_bits": 0, "counter_bits": 0, "window_steps": 0}, "future_steps"),
])
def test_bad_config_names_the_key(kwargs: dict[str, object], key: str) -> None:
    with pytest.raises(ParameterError) as info:
        SecocConfig(**kwargs)  # type: ignore[arg-type]
    text = str(info.value)
    assert text.startswith(f"secoc.{key}:"), text
    assert "\n" not in text


def test_largest_window_fits() -> None:
    config = SecocConfig(window_steps=8, future_steps=7)
    sender, receiver = pair(config)
    # a frame 8 steps late is rebuilt exactly (and is STALE only if outside the window)
    frame = sender.secure(1, PAYLOAD, 100)
    assert receiver.verify_frame("follower_1", 1, frame, 108)[0] is ACCEPTED
    frame = sender.secure(1, PAYLOAD, 101)
    assert receiver.verify_frame("follower_1", 1, frame, 94)[0] is ACCEPTED


def test_trailer_must_fit_the_frame() -> None:
    with pytest.raises(ParameterError, match=r"^secoc\.mac_bits: a 136-bit trailer"):
        SecocConfig(mac_bits=128).max_payload(8)


# --- sender freshness ---------------------------------------------------------------------


def test_freshness_manager_counts_frames_within_a_step() -> None:
    manager = FreshnessManager(SecocConfig(), "plant")
    assert manager.step is None
    assert manager.last is None
    assert [manager.next_freshness(3) for _ in range(3)] == [48, 49, 50]
    assert manager.next_freshness(4) == 64
    assert manager.next_freshness(9) == 144  # a silent node skips steps
    assert manager.step == 9
    assert manager.last == 144
    with pytest.raises(ValueError, match="step 8 comes after step 9"):
        manager.next_freshness(8)


def test_freshness_manager_rejects_a_17th_frame_in_a_step() -> None:
    manager = FreshnessManager(SecocConfig(), "plant")
    for _ in range(16):
        manager.next_freshness(0)
    with pytest.raises(ParameterError, match=r"^secoc\.counter_bits: .*plant.*step 0"):
        manager.next_freshness(0)
    assert manager.next_freshness(1) == 16


def test_freshness_manager_rejects_steps_beyond_the_length() -> None:
    config = SecocConfig(freshness_length=12, counter_bits=4)
    manager = FreshnessManager(config)
    assert manager.next_freshness(255) == 255 << 4
    with pytest.raises(ParameterError, match=r"^secoc\.freshness_length: step 256"):
        manager.next_freshness(256)
    with pytest.raises(ValueError, match=">= 0"):
        FreshnessManager(config).next_freshness(-1)


# --- receiver -----------------------------------------------------------------------------


def test_round_trip() -> None:
    sender, receiver = pair()
    frame = sender.secure(0x101, PAYLOAD, 0)
    assert len(frame) == len(PAYLOAD) + 4
    assert frame[:8] == PAYLOAD
    assert frame[8] == 0  # low 8 bits of freshness (0 << 4) | 0
    assert receiver.verify_frame("follower_1", 0x101, frame, 0) == (ACCEPTED, PAYLOAD)
    fresh, mac = sender.authenticate(0x101, PAYLOAD, 0)
    assert fresh == 1
    assert receiver.verify("follower_1", 0x101, PAYLOAD, fresh, mac, 0) is ACCEPTED
    assert receiver.freshness.latest("follower_1") == 1
    assert receiver.stats == {ACCEPTED: 2}
    assert KEY_A.hex() not in repr(sender) + repr(receiver)


def test_every_flipped_bit_is_a_bad_mac() -> None:
    sender, receiver = pair()
    frame = sender.secure(0x101, PAYLOAD, 7)
    for bit in range(len(frame) * 8):
        damaged = bytearray(frame)
        damaged[bit // 8] ^= 0x80 >> (bit % 8)
        assert receiver.verify_frame("follower_1", 0x101, damaged, 7)[0] is BAD_MAC, bit
    assert receiver.verify_frame("follower_1", 0x101, frame, 7)[0] is ACCEPTED


def test_wrong_data_id_key_or_shape_is_a_bad_mac() -> None:
    sender = SecocSender(SecocConfig(), KEY_A, "leader")
    receiver = SecocReceiver(SecocConfig(), {"leader": KEY_B, "plant": KEY_A})
    frame = sender.secure(0x100, PAYLOAD, 1)
    assert receiver.verify_frame("leader", 0x100, frame, 1)[0] is BAD_MAC  # other key
    assert receiver.verify_frame("plant", 0x101, frame, 1)[0] is BAD_MAC  # other data ID
    assert receiver.verify_frame("plant", 0x100, frame[:3], 1) == (BAD_MAC, b"")
    assert receiver.verify_frame("plant", 0x100, frame, 1)[0] is ACCEPTED
    with pytest.raises(ValueError, match="'follower_9' is not a sender"):
        receiver.verify_frame("follower_9", 0x100, frame, 1)


def test_padding_bits_must_be_zero() -> None:
    config = SecocConfig(mac_bits=20, freshness_bits=6, counter_bits=2)  # 26 bits: 6 pad
    sender, receiver = pair(config)
    frame = bytearray(sender.secure(0x100, PAYLOAD, 1))
    frame[-1] |= 0x01
    assert receiver.verify_frame("follower_1", 0x100, frame, 1)[0] is BAD_MAC
    frame[-1] &= 0xFE
    assert receiver.verify_frame("follower_1", 0x100, frame, 1)[0] is ACCEPTED


def test_replayed_frames_are_rejected_and_reordered_ones_accepted() -> None:
    sender, receiver = pair()
    frames = [sender.secure(0x100 + i, PAYLOAD, 10) for i in range(3)]
    for i in (2, 0, 1):  # the bus delivers them out of order
        assert receiver.verify_frame("follower_1", 0x100 + i, frames[i], 10)[0] is ACCEPTED
    for i in range(3):
        assert receiver.verify_frame("follower_1", 0x100 + i, frames[i], 10)[0] is REPLAYED
    later = sender.secure(0x100, PAYLOAD, 11)
    assert receiver.verify_frame("follower_1", 0x100, later, 11)[0] is ACCEPTED
    # still inside the window, still remembered
    assert receiver.verify_frame("follower_1", 0x101, frames[1], 12)[0] is REPLAYED
    assert receiver.verify_frame("follower_1", 0x100, later, 12)[0] is REPLAYED
    assert receiver.stats == {ACCEPTED: 4, REPLAYED: 5}


def test_late_and_early_frames() -> None:
    config = SecocConfig()  # window 2 steps behind, 1 ahead; rebuilt within 8 either way
    sender = SecocSender(config, KEY_A, "plant")
    frames = {step: sender.secure(0x80, PAYLOAD, step) for step in range(100, 120)}

    def verdict(sent: int, at: int) -> SecocStatus:
        receiver = SecocReceiver(config, {"plant": KEY_A})
        return receiver.verify_frame("plant", 0x80, frames[sent], at)[0]

    assert verdict(110, 110) is ACCEPTED
    assert verdict(110, 111) is ACCEPTED
    assert verdict(110, 112) is ACCEPTED
    assert verdict(110, 113) is STALE
    assert verdict(110, 118) is STALE  # 8 steps behind: still rebuilt exactly
    assert verdict(110, 119) is BAD_MAC  # 9 behind: rebuilt wrong, a forgery as far as known
    assert verdict(110, 109) is ACCEPTED  # 1 step ahead tolerated
    assert verdict(110, 108) is FUTURE
    assert verdict(110, 103) is FUTURE  # 7 ahead: still rebuilt exactly
    assert verdict(110, 102) is BAD_MAC


def test_freshness_rebuilt_across_wrap_around() -> None:
    config = SecocConfig(freshness_bits=8, counter_bits=4)  # wraps every 16 steps
    sender, receiver = pair(config, node="plant")
    rng = random.Random(3)
    wraps = 0
    last_truncated = -1
    for step in range(1000):
        for k in range(rng.randint(0, 5)):
            payload = rng.randbytes(4)
            fresh, mac = sender.authenticate(0x300 + k, payload, step)
            wraps += fresh < last_truncated
            last_truncated = fresh
            at = step + rng.choice((0, 0, 1, 2))  # on time or up to 2 steps late
            assert receiver.verify("plant", 0x300 + k, payload, fresh, mac, at) is ACCEPTED
            latest = receiver.freshness.latest("plant")
            assert latest is not None
            assert latest <= (step << 4) | k
    assert wraps >= 50
    assert receiver.stats[ACCEPTED] > 2000
    assert set(receiver.stats) == {ACCEPTED}


def test_no_freshness_on_the_wire() -> None:
    config = SecocConfig(mac_bits=32, freshness_bits=0, counter_bits=0, window_steps=0,
                         future_steps=0)
    sender, receiver = pair(config)
    assert config.trailer_bytes == 4
    frame = sender.secure(5, PAYLOAD, 40)
    assert receiver.verify_frame("follower_1", 5, frame, 41)[0] is BAD_MAC
    assert receiver.verify_frame("follower_1", 5, frame, 40)[0] is ACCEPTED
    assert receiver.verify_frame("follower_1", 5, frame, 40)[0] is REPLAYED


def test_freshness_verifier_check_records_nothing() -> None:
    verifier = FreshnessVerifier(SecocConfig(), ["plant", "leader"])
    assert verifier.senders == ("plant", "leader")
    assert verifier.reconstruct(0x05, 0) == 5
    assert verifier.reconstruct(0xF0, 0) == 0xF0  # never negative
    expected = 1024 << 4  # a multiple of 256
    assert verifier.reconstruct(0x05, 1024) == expected + 5
    assert verifier.reconstruct(0xF0, 1024) == expected - 16
    assert verifier.reconstruct(0x7F, 1024) == expected + 127
    assert verifier.reconstruct(0x80, 1024) == expected - 128  # a tie goes behind
    assert verifier.check("plant", 80, 5) is ACCEPTED
    assert verifier.check("plant", 80, 5) is ACCEPTED
    assert verifier.accept("plant", 80, 5) is ACCEPTED
    assert verifier.accept("plant", 80, 5) is REPLAYED
    assert verifier.accept("leader", 80, 5) is ACCEPTED  # per sender
    assert verifier.latest("plant") == 80
    with pytest.raises(ValueError, match="'logger' is not a sender"):
        verifier.accept("logger", 80, 5)


# --- forgery rates ------------------------------------------------------------------------


def forged_accepted(mac_bits: int, trials: int, seed: int) -> int:
    """Frames with random payload and random MAC bits, each with the fresh freshness value
    of its own step, against a receiver; how many it accepts."""
    config = SecocConfig(mac_bits=mac_bits)
    receiver = SecocReceiver(config, {"follower_2": KEY_B})
    rng = random.Random(seed)
    mac_bytes = (mac_bits + 7) // 8
    width = 8 + mac_bytes
    noise = rng.randbytes(trials * width)
    shift = mac_bytes * 8 - mac_bits
    verify = receiver.verify
    accepted = 0
    for i in range(trials):
        at = i * width
        payload = noise[at:at + 8]
        mac = int.from_bytes(noise[at + 8:at + width], "big") >> shift
        # the step-i freshness a sender would use: low 8 bits of i << 4
        status = verify("follower_2", 0x102, payload, (i << 4) & 0xFF, mac, i)
        accepted += status is ACCEPTED
        assert status is ACCEPTED or status is BAD_MAC
    return accepted


def test_forged_frames_against_a_24_bit_mac() -> None:
    # 10^5 x 2^-24 = 0.006 expected acceptances: at this seed none
    assert forged_accepted(24, 100_000, seed=2024) == 0


@pytest.mark.slow
def test_forgery_rate_of_a_16_bit_mac() -> None:
    trials, p = 1_000_000, 2.0 ** -16  # 15.26 expected
    low, high = binom.interval(0.9999, trials, p)
    accepted = forged_accepted(16, trials, seed=16)
    assert low <= accepted <= high
    assert (low, high) == (3, 33)  # P(X < 3) and P(X > 33) are each below 5e-5
    assert accepted == 10  # this seed's count, pinned so any change to the layout shows


# --- key files ----------------------------------------------------------------------------

NODES = ["plant", "leader", "follower_1", "follower_2", "follower_3"]


def seeded_ring(seed: int = 1) -> KeyRing:
    return generate_keys(NODES, random.Random(seed).randbytes)


def test_key_file_round_trip(tmp_path: Path) -> None:
    ring = seeded_ring()
    path = tmp_path / "keys.toml"
    write_key_file(path, ring)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["keys.toml"]  # no temporary left
    text = path.read_text()
    assert f'format = "{KEY_FILE_FORMAT}"' in text
    assert "version = 1" in text
    loaded = load_key_file(path)
    assert loaded == ring
    assert loaded.names == tuple(NODES)
    assert loaded.source == str(path)
    assert loaded.mode == 0o600
    assert not loaded.too_open
    for name in NODES:
        assert loaded.key_for(name) == ring.key_for(name)
        assert len(loaded.key_for(name)) == 16
    assert "plant" in loaded
    assert len(loaded) == len(NODES)
    assert list(loaded) == NODES


def test_keys_from_a_file_secure_frames(tmp_path: Path) -> None:
    path = tmp_path / "keys.toml"
    write_key_file(path, generate_keys(NODES))
    ring = load_key_file(path)
    config = SecocConfig()
    sender = SecocSender(config, ring.key_for("follower_2"), "follower_2")
    receiver = SecocReceiver(config, ring.keys_for(["plant", "follower_1", "follower_2"]))
    assert receiver.senders == ("plant", "follower_1", "follower_2")
    frame = sender.secure(0x102, PAYLOAD, 3)
    assert receiver.verify_frame("follower_2", 0x102, frame, 3)[0] is ACCEPTED
    assert receiver.verify_frame("follower_1", 0x102, frame, 3)[0] is BAD_MAC


def test_key_file_is_never_readable_by_others(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "keys.toml"
    renames: list[tuple[str, int, int]] = []
    real_replace = os.replace

    def spy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        info = os.stat(src)
        renames.append((str(src), stat.S_IMODE(info.st_mode), info.st_size))
        real_replace(src, dst)

    monkeypatch.setattr(keys_module.os, "replace", spy)
    old_umask = os.umask(0)  # even with no umask at all
    try:
        write_key_file(path, seeded_ring())
    finally:
        os.umask(old_umask)
    ((tmp, mode, size),) = renames
    assert Path(tmp).parent == tmp_path
    assert mode == 0o600
    assert size == path.stat().st_size  # complete before it got its name
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_key_file_is_not_overwritten_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "keys.toml"
    write_key_file(path, seeded_ring(1))
    with pytest.raises(KeyFileError, match="already exists") as info:
        write_key_file(path, seeded_ring(2))
    assert str(path) in str(info.value)
    assert load_key_file(path) == seeded_ring(1)
    path.chmod(0o644)
    write_key_file(path, seeded_ring(2), overwrite=True)
    assert load_key_file(path) == seeded_ring(2)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(KeyFileError, match="is a folder"):
        write_key_file(tmp_path, seeded_ring())
    with pytest.raises(KeyFileError, match="cannot write"):
        write_key_file(tmp_path / "missing" / "keys.toml", seeded_ring())


GOOD_HEX = "2b7e151628aed2a6abf7158809cf4f3c"
HEADER = f'format = "{KEY_FILE_FORMAT}"\nversion = 1\n\n[keys]\n'


@pytest.mark.parametrize(("text", "expected"), [
    ("format = \n", "not valid TOML"),
    (HEADER + f'plant = "{GOOD_HEX}"\nplant = "{GOOD_HEX}"\n', "not valid TOML"),
    (HEADER.replace(KEY_FILE_FORMAT, "other"), 'format: must be "canconsensus-secoc-keys"'),
    (HEADER.replace("version = 1\n", ""), "version: must be 1, got nothing"),
    (HEADER.replace("version = 1", "version = 2"), "version: must be 1, got 2"),
    (HEADER.replace("version = 1", "version = true"), "version: must be 1, got True"),
    (HEADER.replace("[keys]\n", ""), "keys: must be a table"),
    (HEADER.replace("[keys]\n", "keys = 3\n"), "keys: must be a table of node = hex key, got an"),
    (HEADER + "[extra]\n", "'extra': unknown key"),
    (HEADER + f'plant = "{GOOD_HEX[:-1]}"\n', "keys.plant (line 5): must be 32 hex digits"),
    (HEADER + f'leader = "{GOOD_HEX}"\nplant = "{GOOD_HEX}00"\n',
     "keys.plant (line 6): must be 32 hex digits (a 128-bit key), got 34"),
    (HEADER + f'plant = "{GOOD_HEX[:-1]}g"\n', "keys.plant (line 5): holds a character that"),
    (HEADER + f'plant = "0x{GOOD_HEX[2:]}"\n', "keys.plant (line 5): holds a character that"),
    (HEADER + "plant = 12\n", "keys.plant (line 5): must be a string of 32 hex digits, got an"),
    (HEADER + f'"bad\\nname" = "{GOOD_HEX}"\n', "keys.'bad\\nname': not a node name"),
    (f'format = "{KEY_FILE_FORMAT}"\nversion = 1\nkeys.plant = "{GOOD_HEX[:8]}"\n',
     "keys.plant (line 3): must be 32 hex digits"),
    ("\xff", "not valid TOML"),
])
def test_bad_key_file_is_one_line(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "keys.toml"
    path.write_text(text, encoding="utf-8")
    path.chmod(0o600)
    with pytest.raises(KeyFileError) as info:
        load_key_file(path)
    message = str(info.value)
    assert isinstance(info.value, CanConsensusError)
    assert isinstance(info.value, ValueError)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert expected in message, message
    assert GOOD_HEX[4:20] not in message  # no key material echoed


def test_missing_unreadable_and_binary_key_files(tmp_path: Path) -> None:
    cases = {tmp_path / "nope.toml": "no such key file", tmp_path: "is a folder"}
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    binary.chmod(0o600)
    cases[binary] = "not a text file"
    for path, expected in cases.items():
        with pytest.raises(KeyFileError) as info:
            load_key_file(path)
        message = str(info.value)
        assert "\n" not in message
        assert message.startswith(f"{path}: ")
        assert expected in message


def test_node_without_a_key(tmp_path: Path) -> None:
    path = tmp_path / "keys.toml"
    write_key_file(path, generate_keys(["plant", "leader"]))
    ring = load_key_file(path)
    with pytest.raises(KeyFileError) as info:
        ring.key_for("follower_7")
    message = str(info.value)
    assert "\n" not in message
    assert message == f"{path}: no key for node 'follower_7' (keys for: plant, leader)"
    with pytest.raises(KeyFileError, match="no key for node 'follower_7'"):
        ring.keys_for(["plant", "follower_7"])
    with pytest.raises(KeyFileError, match=r"^key ring: no key for node 'x' \(keys for: none\)"):
        KeyRing({}).key_for("x")


def test_key_file_open_to_others_warns(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "keys.toml"
    write_key_file(path, seeded_ring())
    with caplog.at_level(logging.WARNING, logger=keys_module.__name__):
        assert not load_key_file(path).too_open
    assert caplog.records == []
    for mode in (0o644, 0o640, 0o604, 0o620):
        path.chmod(mode)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger=keys_module.__name__):
            ring = load_key_file(path)
        assert ring.too_open
        assert ring == seeded_ring()
        (record,) = caplog.records
        assert record.levelno == logging.WARNING
        assert str(path) in record.getMessage()
        assert f"mode {mode:04o}" in record.getMessage()
        assert "\n" not in record.getMessage()


def test_key_ring_repr_hides_keys() -> None:
    ring = seeded_ring()
    shown = repr(ring) + str(ring) + format(ring)
    for name in NODES:
        key = ring.key_for(name)
        assert key.hex() not in shown
        assert key.hex().upper() not in shown
        assert repr(key) not in shown
        assert name in shown
    assert "keys hidden" in shown


def test_generate_keys() -> None:
    ring = generate_keys(NODES)
    keys = [ring.key_for(name) for name in NODES]
    assert len(set(keys)) == len(NODES)
    assert all(len(key) == 16 for key in keys)
    assert ring.source is None
    assert not ring.too_open
    assert seeded_ring(5) == seeded_ring(5)
    assert seeded_ring(5) != seeded_ring(6)
    with pytest.raises(ParameterError, match=r"^node_names: plant is named twice"):
        generate_keys(["plant", "plant"])
    with pytest.raises(ParameterError, match=r"^node_names: 'a b' is not a node name"):
        generate_keys(["a b"])
    with pytest.raises(ParameterError, match=r"^random_bytes: asked for 16 bytes"):
        generate_keys(["plant"], lambda n: bytes(n - 1))
    with pytest.raises(ValueError, match="16 bytes"):
        KeyRing({"plant": bytes(15)})


# ----------------------------------------------------------------- canconsensus keys


def test_keys_command_writes_one_key_per_sender(tmp_path: Path, capsys: Any) -> None:
    from canconsensus.cli.main import main

    out = tmp_path / "k.toml"
    assert main(["keys", "paper", "-o", str(out)]) == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    ring = load_key_file(out)
    assert ring.names == ("plant", "leader", "follower_1", "follower_2", "follower_3")
    err = capsys.readouterr().err
    assert ring.key_for("plant").hex() not in err  # never printed
    before = out.read_bytes()
    assert main(["keys", "paper", "-o", str(out)]) == 1
    assert "exists; give --force" in capsys.readouterr().err
    assert out.read_bytes() == before  # nothing already written is lost
    assert main(["keys", "paper", "-o", str(out), "--force"]) == 0
    assert out.read_bytes() != before
    assert main(["keys", "paper", "-o", str(tmp_path)]) == 1
    assert "is a folder" in capsys.readouterr().err
