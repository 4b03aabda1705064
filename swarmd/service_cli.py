"""``swarmd install-service`` and ``swarmd uninstall-service``: the systemd unit on a companion.

One template unit, ``swarmd@.service``, runs one daemon per drone config: ``swarmd@drone1``
runs ``swarmd run --config /etc/swarmd/drone1.toml`` as the system user ``swarmd`` (member of
``dialout`` for the MAVLink serial port), with ``Type=notify`` (the daemon says READY itself),
a watchdog fed from the tick, ``Restart=on-failure`` and a hardened sandbox. The unit text is
:func:`unit_text`; ``etc/systemd/swarmd@.service`` in the repository is its rendering for
``/usr/local/bin/swarmd`` (a test keeps the two equal), and the installer renders it for the
``swarmd`` executable actually installed, so a virtual environment works too.

    swarmd install-service --drone drone1     unit, /etc/swarmd/drone1.toml skeleton, user
    systemctl enable --now swarmd@drone1
    swarmd uninstall-service                  unit removed; configs and records are kept

``--root DIR`` writes under DIR instead of / (packaging, tests) and then never calls
``systemctl`` or ``useradd``; ``--dry-run`` only prints what it would do.
"""

from __future__ import annotations

import argparse
import grp
import os
import pwd
import shutil
import subprocess
import sys
from pathlib import Path

UNIT_NAME = "swarmd@.service"
UNIT_DIR = "/etc/systemd/system"
CONFIG_DIR = "/etc/swarmd"
STATE_DIR = "/var/lib/swarmd"  # StateDirectory=swarmd: the MCAP records
RUNTIME_DIR = "/run/swarmd"  # RuntimeDirectory=swarmd: the control sockets
USER = "swarmd"
SERIAL_GROUP = "dialout"
DEFAULT_EXEC = "/usr/local/bin/swarmd"
WATCHDOG_SEC = 5  # the tick pings every 2.5 s; a tick stalled for 5 s gets the daemon restarted
EXIT_CONFIG = 2  # swarmd's exit status for a bad config: restarting cannot help

# Serial adapters a flight controller shows up as (names from /proc/devices): USB CDC ACM
# (Pixhawk over USB), USB serial bridges, on-board UARTs (PC, Raspberry Pi, Jetson).
SERIAL_DEVICES = ("char-ttyACM", "char-ttyUSB", "char-ttyS", "char-ttyAMA", "char-ttyTHS")


def unit_text(exec_path: str = DEFAULT_EXEC, *, user: str = USER,
              config_dir: str = CONFIG_DIR) -> str:
    """The ``swarmd@.service`` template unit for the ``swarmd`` executable at ``exec_path``."""
    devices = "\n".join(f"DeviceAllow={d} rw" for d in SERIAL_DEVICES)
    return f"""\
# swarmd@.service: one swarmd daemon per drone config; written by `swarmd install-service`
# (swarmd/service_cli.py renders it; edit there). `systemctl enable --now swarmd@drone1` runs
# `swarmd run --config {config_dir}/drone1.toml`. Logs: `journalctl -u swarmd@drone1 -o cat`
# (JSON lines). Status: `systemctl status swarmd@drone1` shows the daemon's mode and gamma;
# `sudo swarmd ctl -s {RUNTIME_DIR}/drone1.sock status` asks the daemon itself.
[Unit]
Description=swarmd time-coordination daemon for drone %i
Wants=network-online.target
After=network-online.target
ConditionPathExists={config_dir}/%i.toml
# a daemon that keeps failing stops being restarted: 5 starts in 2 minutes
StartLimitIntervalSec=120
StartLimitBurst=5

[Service]
Type=notify
NotifyAccess=main
ExecStart={exec_path} run --config {config_dir}/%i.toml
# the daemon pings from its control tick every WatchdogSec/2; a stalled tick gets it killed
# (SIGABRT) and restarted
WatchdogSec={WATCHDOG_SEC}s
Restart=on-failure
RestartSec=2s
# a config error (exit status {EXIT_CONFIG}) is not fixed by restarting
RestartPreventExitStatus={EXIT_CONFIG}
TimeoutStartSec=60s
# SIGTERM: the daemon stops, finishes its MCAP file (at most 5 s) and exits 0
TimeoutStopSec=20s
Environment=PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
SyslogIdentifier=swarmd-%i

# a dedicated user; dialout for the flight controller's serial port
User={user}
Group={user}
SupplementaryGroups={SERIAL_GROUP}
# /run/swarmd/<drone>.sock (kept while a sibling instance runs), /var/lib/swarmd/*.mcap
RuntimeDirectory=swarmd
RuntimeDirectoryMode=0750
RuntimeDirectoryPreserve=yes
StateDirectory=swarmd
StateDirectoryMode=0750
WorkingDirectory={STATE_DIR}
ReadOnlyPaths={config_dir}
UMask=0077

# the sandbox: see `systemd-analyze security swarmd@drone1.service`
NoNewPrivileges=yes
CapabilityBoundingSet=
AmbientCapabilities=
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
PrivateIPC=yes
PrivateMounts=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectClock=yes
ProtectHostname=yes
ProtectProc=invisible
ProcSubset=pid
RestrictNamespaces=yes
RestrictRealtime=yes
RestrictSUIDSGID=yes
LockPersonality=yes
MemoryDenyWriteExecute=yes
RemoveIPC=yes
KeyringMode=private
# devices: none but the serial ports a flight controller uses
DevicePolicy=closed
{devices}
# sockets: the control socket and sd_notify (unix), UDP/Zenoh (inet), interface lists (netlink)
RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK
SystemCallArchitectures=native
SystemCallFilter=@system-service
SystemCallFilter=~@privileged @resources
SystemCallErrorNumber=EPERM

[Install]
WantedBy=multi-user.target
"""


def config_skeleton(drone: str) -> str:
    """A starting config for one drone under the unit (absolute paths the sandbox allows)."""
    return f"""\
# {CONFIG_DIR}/{drone}.toml, written by `swarmd install-service --drone {drone}`: the daemon of
# `systemctl start swarmd@{drone}`. Every key with its default and meaning: etc/swarmd.toml of
# the swarmd sources. The unit's sandbox makes everything read-only but {STATE_DIR} (records)
# and {RUNTIME_DIR} (the control socket); this folder is read-only to the daemon.

[drone]
id = "{drone}"
# the mission file (swarmd-mission/1); relative paths are relative to this folder
mission = "missions/mission.toml"

[transport]
# bind on every interface, send to each peer drone (edit the addresses), or zenoh://...
url = "udp://0.0.0.0:47000?peer=192.0.2.2:47000&peer=192.0.2.3:47000"
# key_file = "swarm.key"   # HMAC-SHA256 swarm key: chown {USER}, chmod 600

[vehicle]
# the flight controller: a USB/serial link (the unit grants {SERIAL_GROUP}), or MAVLink over UDP
url = "mavlink+serial:///dev/ttyACM0?baud=921600"

[recording]
path = "{STATE_DIR}/{{drone}}-{{start}}.mcap"

[control]
socket = "{RUNTIME_DIR}/{{drone}}.sock"
"""


def _swarmd_executable() -> str:
    """The absolute path of the ``swarmd`` console script of this installation."""
    here = Path(sys.executable).parent / "swarmd"
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    found = shutil.which("swarmd")
    return str(Path(found).resolve()) if found else DEFAULT_EXEC


def _under(root: str, path: str) -> Path:
    return Path(root) / path.lstrip("/") if root != "/" else Path(path)


def _say(msg: str) -> None:
    print(f"swarmd install-service: {msg}")


def _run(cmd: list[str], dry: bool) -> int:
    _say("$ " + " ".join(cmd))
    if dry:
        return 0
    return subprocess.run(cmd, check=False).returncode


def _ensure_user(user: str, dry: bool) -> None:
    try:
        pwd.getpwnam(user)
        _say(f"user {user} exists")
        return
    except KeyError:
        pass
    groups = [SERIAL_GROUP] if _group_exists(SERIAL_GROUP) else []
    cmd = ["useradd", "--system", "--user-group", "--no-create-home", "--home-dir", STATE_DIR,
           "--shell", "/usr/sbin/nologin"] + (["--groups", ",".join(groups)] if groups else [])
    if _run([*cmd, user], dry) != 0:
        from swarmd.errors import SwarmdError

        raise SwarmdError(f"could not create the system user {user} (useradd failed)")


def _group_exists(name: str) -> bool:
    try:
        grp.getgrnam(name)
    except KeyError:
        return False
    return True


def _write(path: Path, text: str, mode: int, force: bool, dry: bool) -> bool:
    if path.exists() and not force:
        _say(f"kept {path} (exists; --force replaces it)")
        return False
    _say(f"{'would write' if dry else 'wrote'} {path}")
    if not dry:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        tmp.chmod(mode)
        tmp.replace(path)
    return True


def _cmd_install(args: argparse.Namespace) -> int:
    root = args.root
    real = root == "/"
    exec_path = args.exec_path or _swarmd_executable()
    unit = _under(root, f"{args.unit_dir}/{UNIT_NAME}")
    if args.print_unit:
        print(unit_text(exec_path, user=args.user, config_dir=args.config_dir), end="")
        return 0
    if real and os.geteuid() != 0 and not args.dry_run:
        from swarmd.errors import SwarmdError

        raise SwarmdError("installing the service needs root (or --root DIR, or --dry-run)")
    _write(unit, unit_text(exec_path, user=args.user, config_dir=args.config_dir), 0o644,
           True, args.dry_run)
    for drone in args.drone:
        _write(_under(root, f"{args.config_dir}/{drone}.toml"), config_skeleton(drone), 0o644,
               args.force, args.dry_run)
    if real and not args.no_user:
        _ensure_user(args.user, args.dry_run)
    if real and not args.no_reload:
        _run(["systemctl", "daemon-reload"], args.dry_run)
    names = " ".join(f"swarmd@{d}" for d in args.drone) or "swarmd@DRONE"
    _say(f"next: edit {args.config_dir}/<drone>.toml (and its mission), then "
         f"`systemctl enable --now {names}`")
    return 0


def _cmd_uninstall(args: argparse.Namespace) -> int:
    root = args.root
    real = root == "/"
    unit = _under(root, f"{args.unit_dir}/{UNIT_NAME}")
    if real and os.geteuid() != 0 and not args.dry_run:
        from swarmd.errors import SwarmdError

        raise SwarmdError("removing the service needs root (or --root DIR, or --dry-run)")
    if real and not args.no_reload:
        # stop and disable every instance; failures (none running) are fine
        _run(["systemctl", "disable", "--now", "swarmd@*.service"], args.dry_run)
    if unit.exists():
        _say(f"{'would remove' if args.dry_run else 'removed'} {unit}")
        if not args.dry_run:
            unit.unlink()
    else:
        _say(f"{unit} is not installed")
    if real and not args.no_reload:
        _run(["systemctl", "daemon-reload"], args.dry_run)
    _say(f"kept {args.config_dir} (configs), {STATE_DIR} (records) and the user {args.user}")
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", default="/", help="write under this folder instead of / (then no "
                   "systemctl, no useradd)")
    p.add_argument("--unit-dir", default=UNIT_DIR, help=f"default {UNIT_DIR}")
    p.add_argument("--config-dir", default=CONFIG_DIR, help=f"default {CONFIG_DIR}")
    p.add_argument("--user", default=USER, help=f"the service's system user (default {USER})")
    p.add_argument("--no-reload", action="store_true", help="do not run systemctl")
    p.add_argument("--dry-run", action="store_true", help="print what would be done")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("install-service", help="install the systemd unit swarmd@.service",
                       description="Write the systemd template unit swarmd@.service (one "
                       "instance per drone config: swarmd@drone1 runs "
                       "/etc/swarmd/drone1.toml), a config skeleton per --drone, create the "
                       "system user and reload systemd.")
    _common(p)
    p.add_argument("--drone", action="append", default=[],
                   help="write a config skeleton for this drone id (repeatable)")
    p.add_argument("--exec", dest="exec_path",
                   help="the swarmd executable for ExecStart (default: this installation's)")
    p.add_argument("--force", action="store_true", help="replace existing config files")
    p.add_argument("--no-user", action="store_true", help="do not create the system user")
    p.add_argument("--print", dest="print_unit", action="store_true",
                   help="print the unit and exit")
    p.set_defaults(func=_cmd_install)

    u = sub.add_parser("uninstall-service", help="remove the systemd unit",
                       description="Stop and disable every swarmd@ instance and remove the "
                       "unit; configs, records and the user are kept.")
    _common(u)
    u.set_defaults(func=_cmd_uninstall)
