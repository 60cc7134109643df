"""Keys (flight/keys.py) and where they go: a key file must be a private regular file of 64 hex characters,
a bad one is refused with a message that never holds the key, and no key reaches a log or a settings dump."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from flight.keys import KeyFileError, describe, load_key_file, new_key, parse_key, write_key_file
from tests.conftest import REPO

KEY = bytes(range(1, 33))


def test_a_written_key_file_is_private_reads_back_and_is_never_overwritten(tmp_path):
    path = write_key_file(tmp_path / "k", KEY)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_key_file(path) == KEY
    with pytest.raises(FileExistsError):
        write_key_file(path, new_key())
    assert load_key_file(path) == KEY
    assert new_key() != new_key() and len(new_key()) == 32


@pytest.mark.parametrize(
    "text, message",
    [
        ("00" * 31, "got 62 characters"),
        ("zz" * 32, "not hex"),
        ("00" * 32, "all-zero key"),
        ("", "got 0 characters"),
    ],
)
def test_a_malformed_key_is_refused(text, message):
    with pytest.raises(KeyFileError, match=message):
        parse_key(text, "here")


def test_a_key_file_others_can_read_is_refused_and_the_message_does_not_hold_the_key(tmp_path):
    path = write_key_file(tmp_path / "k", KEY)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="readable by others.*chmod 600") as info:
        load_key_file(path)
    assert KEY.hex() not in str(info.value)


def test_what_is_not_a_key_file_is_refused_at_once(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    link = tmp_path / "zero"
    link.symlink_to("/dev/zero")
    big = tmp_path / "big"
    big.write_bytes(b"a" * 10_000_000)
    os.chmod(big, 0o600)
    done = threading.Event()
    errors = []

    def attempt():
        for path, message in (
            (fifo, "not a regular file"),
            (link, "not a regular file"),
            (tmp_path, "not a regular file"),
            (big, "more than 4096 bytes"),
            (tmp_path / "missing", "No such file"),
        ):
            try:
                load_key_file(path)
                errors.append(f"{path}: accepted")
            except KeyFileError as exc:
                if message not in str(exc):
                    errors.append(f"{path}: {exc}")
        done.set()

    threading.Thread(target=attempt, daemon=True).start()
    assert done.wait(10.0), "a key file read blocked"  # a FIFO must never be waited on
    assert errors == []


def test_a_fingerprint_identifies_a_key_without_revealing_it():
    assert describe(KEY).startswith("sha256:") and len(describe(KEY)) == 15
    assert KEY.hex()[:8] not in describe(KEY) and describe(None) == "none"
    assert describe(KEY) != describe(new_key())


def test_the_flight_process_logs_fingerprints_never_keys(tmp_path):
    from flight.main import build_parser, loggable_settings, resolve_settings

    mavlink_key, cloud_key = new_key(), new_key()
    args = build_parser().parse_args(
        [
            "--mission",
            str(REPO / "missions" / "five_obstacles.yaml"),
            "--mavlink",
            "udpin://127.0.0.1:14540",
            "--mavlink-key-file",
            str(write_key_file(tmp_path / "m", mavlink_key)),
            "--cloud-key-file",
            str(write_key_file(tmp_path / "c", cloud_key)),
        ]
    )
    settings = resolve_settings(args)
    assert settings.mavlink_key == mavlink_key and settings.cloud_key == cloud_key
    logged = repr(loggable_settings(settings)) + repr(settings)
    assert mavlink_key.hex() not in logged and cloud_key.hex() not in logged
    assert describe(mavlink_key) in logged and describe(cloud_key) in logged


def test_an_inline_key_in_a_config_others_can_read_is_refused_with_exit_2(tmp_path):
    config = tmp_path / "companion.yaml"
    config.write_text(
        f"mission: {REPO / 'missions' / 'five_obstacles.yaml'}\nmavlink: udpin://127.0.0.1:14540\n"
        f"cloud_key: {KEY.hex()}\n"
    )
    os.chmod(config, 0o644)
    result = subprocess.run(
        [sys.executable, "-m", "flight", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "readable by others" in result.stderr and "Traceback" not in result.stderr
    assert KEY.hex() not in result.stderr + result.stdout
    os.chmod(config, 0o600)
    from flight.main import build_parser, resolve_settings

    assert resolve_settings(build_parser().parse_args(["--config", str(config)])).cloud_key == KEY


def test_signing_over_a_serial_port_is_refused(tmp_path):
    from flight.main import ConfigError, build_parser, resolve_settings

    args = build_parser().parse_args(
        [
            "--mission",
            str(REPO / "missions" / "five_obstacles.yaml"),
            "--mavlink",
            "serial:///dev/ttyAMA0:921600",
            "--mavlink-key-file",
            str(write_key_file(tmp_path / "m", KEY)),
            "--insecure-cloud",
        ]
    )
    with pytest.raises(ConfigError, match="UDP only"):
        resolve_settings(args)


# ---------------------------------------------------------------------------------------------------
# Who owns a key, who can write a config (as ssh insists: the effective user's or root's, not writable)

OTHER_UID = 65534  # nobody


def _owned_by_another_user(path):
    if os.geteuid() != 0:
        pytest.skip("only root can give a file away")
    os.chown(path, OTHER_UID, -1)
    return path


def test_a_key_file_owned_by_another_user_is_refused(tmp_path):
    path = _owned_by_another_user(write_key_file(tmp_path / "k", KEY))
    with pytest.raises(KeyFileError, match=f"owned by uid {OTHER_UID}") as info:
        load_key_file(path)
    assert KEY.hex() not in str(info.value) and "\n" not in str(info.value)
    os.chown(path, os.geteuid(), -1)
    assert load_key_file(path) == KEY


def test_a_config_with_an_inline_key_owned_by_another_user_is_refused(tmp_path):
    from flight.main import build_parser, resolve_settings

    config = tmp_path / "companion.yaml"
    config.write_text(f"mission: {REPO / 'missions' / 'five_obstacles.yaml'}\ncloud_key: {KEY.hex()}\n")
    os.chmod(config, 0o600)
    _owned_by_another_user(config)
    with pytest.raises(KeyFileError, match=f"owned by uid {OTHER_UID}") as info:
        resolve_settings(build_parser().parse_args(["--config", str(config)]))
    assert KEY.hex() not in str(info.value)


@pytest.mark.parametrize("mode", [0o620, 0o602, 0o666])
def test_a_config_the_group_or_others_can_write_is_refused_with_exit_2(tmp_path, mode):
    config = tmp_path / "companion.yaml"
    config.write_text(f"mission: {REPO / 'missions' / 'five_obstacles.yaml'}\n")
    os.chmod(config, mode)
    result = subprocess.run(
        [sys.executable, "-m", "flight", "--config", str(config), "--insecure-cloud"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert "chmod go-w" in result.stderr and "writable by the group or others" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def test_a_config_only_its_owner_can_write_is_read(tmp_path):
    from flight.main import build_parser, resolve_settings

    config = tmp_path / "companion.yaml"
    config.write_text(f"mission: {REPO / 'missions' / 'five_obstacles.yaml'}\n")
    for mode in (0o644, 0o600, 0o444):
        os.chmod(config, mode)
        settings = resolve_settings(build_parser().parse_args(["--config", str(config), "--insecure-cloud"]))
        assert settings.mission == REPO / "missions" / "five_obstacles.yaml"
