"""Run a command under the sandbox of a systemd unit's ``[Service]`` section, without a systemd manager.

``python tests/unit_sandbox.py UNIT --writable DIR --user UID --workdir DIR -- COMMAND...`` (as root).

Where PID 1 is not systemd (the development VMs: ``systemd-run`` has no manager to talk to and
``systemd-nspawn`` is not installed), this applies the unit's directives with the kernel interfaces
systemd uses for them, read from the unit file itself, then executes COMMAND:

- seccomp (libseccomp through ctypes, one filter per directive as systemd stacks them):
  ``SystemCallFilter=`` (groups expanded by this machine's ``systemd-analyze syscall-filter``; an
  allow list takes ``@default`` too; ``~`` lines remove from it), ``SystemCallErrorNumber=``,
  ``SystemCallArchitectures=native``, ``MemoryDenyWriteExecute=`` (mmap with PROT_WRITE|PROT_EXEC,
  mprotect/pkey_mprotect with PROT_EXEC, shmat with SHM_EXEC refused, as systemd 252 does),
  ``RestrictAddressFamilies=`` (socket() of another family: EAFNOSUPPORT), ``RestrictNamespaces=``
  (clone/unshare/setns with a namespace flag: EPERM; clone3: ENOSYS), ``LockPersonality=``,
  ``RestrictRealtime=``, ``RestrictSUIDSGID=`` (chmod family), ``ProtectClock=`` (@clock),
  ``ProtectKernelModules=`` (@module), ``ProtectKernelLogs=`` (syslog), ``ProtectHostname=`` (a UTS
  namespace, sethostname/setdomainname refused);
- a private mount namespace (``PrivateMounts=``): ``ProtectSystem=strict`` (every mount read-only but
  /dev, /proc and the ``--writable`` directories, which stand in for ``StateDirectory=``),
  ``ProtectKernelTunables=`` (/proc/sys and /sys read-only), ``ProtectControlGroups=``,
  ``ProtectProc=invisible`` (a procfs with hidepid=invisible), ``ProtectHome=yes`` (/home, /root,
  /run/user empty and read-only, except the Python installation COMMAND's interpreter lives in),
  ``PrivateTmp=`` (a private /var/tmp; /tmp stays, read-only but for the ``--writable`` directories:
  stricter than the unit);
- the process: ``User=``/``Group=`` (``--user``, ``--group``: the unit's user need not exist here),
  ``SupplementaryGroups=`` dropped (stricter), ``CapabilityBoundingSet=`` emptied,
  ``AmbientCapabilities=``, ``NoNewPrivileges=``, ``UMask=``, ``LimitNOFILE=``, ``Environment=``,
  ``WorkingDirectory=`` (``--workdir``).

What needs the manager is not applied (``NOT_APPLIED`` says why for each): cgroup limits
(``MemoryMax=``, ``MemoryHigh=``, ``TasksMax=``: the test compares peak RSS and threads with them),
the cgroup device and IP firewalls (``DevicePolicy=``, ``DeviceAllow=``, ``IPAddress*=``), ``RemoveIPC=``
and the restart and start-limit logic. A directive the unit holds that this file does not classify is
an error, so the unit cannot gain a sandbox setting that goes untested unnoticed.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import os
import resource
import shlex
import socket
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

# Applied here (see the module docstring for how).
APPLIED = frozenset({
    "SystemCallFilter", "SystemCallErrorNumber", "SystemCallArchitectures", "MemoryDenyWriteExecute",
    "RestrictAddressFamilies", "RestrictNamespaces", "LockPersonality", "RestrictRealtime", "RestrictSUIDSGID",
    "ProtectClock", "ProtectKernelModules", "ProtectKernelLogs", "ProtectHostname", "PrivateMounts",
    "ProtectSystem", "ProtectKernelTunables", "ProtectControlGroups", "ProtectProc", "ProtectHome", "PrivateTmp",
    "User", "Group", "SupplementaryGroups", "CapabilityBoundingSet", "AmbientCapabilities", "NoNewPrivileges",
    "UMask", "LimitNOFILE", "Environment", "WorkingDirectory", "StateDirectory",
})  # fmt: skip
NOT_APPLIED = {
    "MemoryMax": "a cgroup limit (the test checks peak RSS against it)",
    "MemoryHigh": "a cgroup limit (the test checks peak RSS against it)",
    "TasksMax": "a cgroup limit (the test checks the thread count against it)",
    "DevicePolicy": "the cgroup device controller",
    "DeviceAllow": "the cgroup device controller",
    "IPAddressDeny": "a cgroup BPF firewall (the test talks to 127.0.0.1 only, which the unit allows)",
    "IPAddressAllow": "a cgroup BPF firewall",
    "RemoveIPC": "cleanup by the manager after the service stops",
    "StateDirectoryMode": "the manager's chmod at start (the test's --writable directories stand in)",
    "ConfigurationDirectory": "the manager's mkdir (the test passes its own configuration file)",
    "ConfigurationDirectoryMode": "the manager's mkdir",
}
# No sandbox meaning: the manager's bookkeeping, start/stop/restart logic, logging, or what the test replaces.
INERT = frozenset({
    "Type", "NotifyAccess", "ExecStart", "ExecStartPre", "TimeoutStartSec", "WatchdogSec", "Restart",
    "RestartSec", "RestartPreventExitStatus", "KillSignal", "TimeoutStopSec", "KillMode", "StandardOutput",
    "StandardError", "SyslogIdentifier",
})  # fmt: skip

PR_SET_NO_NEW_PRIVS = 38
PR_CAPBSET_DROP = 24
CLONE_NEWNS, CLONE_NEWUTS = 0x00020000, 0x04000000
NAMESPACE_FLAGS = (0x00020000, 0x02000000, 0x04000000, 0x08000000, 0x10000000, 0x20000000, 0x40000000, 0x80)
MS_RDONLY, MS_NOSUID, MS_NODEV, MS_NOEXEC = 0x1, 0x2, 0x4, 0x8
MS_REMOUNT, MS_BIND, MS_REC, MS_PRIVATE = 0x20, 0x1000, 0x4000, 0x40000
MS_NOATIME, MS_NODIRATIME, MS_RELATIME = 0x400, 0x800, 0x200000
MOUNT_FLAGS = {"nosuid": MS_NOSUID, "nodev": MS_NODEV, "noexec": MS_NOEXEC, "noatime": MS_NOATIME,
               "nodiratime": MS_NODIRATIME, "relatime": MS_RELATIME}  # fmt: skip
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
S_ISUID, S_ISGID = 0o4000, 0o2000
SCHED_FIFO, SCHED_RR, SCHED_DEADLINE = 1, 2, 6
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_NE, SCMP_CMP_EQ, SCMP_CMP_GE, SCMP_CMP_MASKED_EQ = 1, 4, 5, 7
AF_MAX = 46  # Linux <linux/socket.h>


def scmp_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


class _ArgCmp(ctypes.Structure):
    _fields_ = [
        ("arg", ctypes.c_uint),
        ("op", ctypes.c_int),
        ("datum_a", ctypes.c_uint64),
        ("datum_b", ctypes.c_uint64),
    ]


def _libseccomp() -> ctypes.CDLL:
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.POINTER(_ArgCmp)]  # fmt: skip
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    lib.seccomp_release.argtypes = [ctypes.c_void_p]
    return lib


class Filter:
    """One seccomp filter: a default action and rules (syscall, action, argument comparisons)."""

    def __init__(self, lib: ctypes.CDLL, default: int) -> None:
        self.lib = lib
        self.ctx = lib.seccomp_init(default)
        if not self.ctx:
            raise OSError("seccomp_init failed")

    def rule(self, action: int, name: str, *cmps: tuple[int, int, int, int]) -> None:
        nr = self.lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:
            return  # not a syscall of this architecture
        arr = (_ArgCmp * max(1, len(cmps)))(*[_ArgCmp(*c) for c in cmps])
        rc = self.lib.seccomp_rule_add_array(self.ctx, action, nr, len(cmps), arr)
        if rc < 0:
            raise OSError(-rc, f"seccomp rule for {name}: {os.strerror(-rc)}")

    def load(self) -> None:
        rc = self.lib.seccomp_load(self.ctx)
        self.lib.seccomp_release(self.ctx)
        if rc < 0:
            raise OSError(-rc, f"seccomp_load: {os.strerror(-rc)}")


def read_service(unit: Path) -> dict[str, list[str]]:
    """The ``[Service]`` directives of ``unit``: key -> values in order (an empty value resets)."""
    section = ""
    out: dict[str, list[str]] = {}
    for raw in unit.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        if section != "Service":
            continue
        key, _, value = line.partition("=")
        values = out.setdefault(key.strip(), [])
        if value.strip():
            values.append(value.strip())
        else:
            values.clear()
    unknown = sorted(set(out) - APPLIED - set(NOT_APPLIED) - INERT)
    if unknown:
        raise SystemExit(f"{unit}: directives this sandbox does not classify: {', '.join(unknown)}")
    return out


def syscall_groups() -> dict[str, list[str]]:
    """``@group`` -> members (names and ``@``groups) as this machine's systemd defines them."""
    text = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True, text=True, check=True).stdout
    groups: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif line.startswith("    ") and not line.strip().startswith("#") and current is not None:
            current.append(line.strip())
        elif not line.startswith(" "):
            current = None
    return groups


def expand(names: Iterable[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for name in names:
        out |= expand(groups[name], groups) if name.startswith("@") else {name}
    return out


def allowed_syscalls(service: dict[str, list[str]], groups: dict[str, list[str]]) -> set[str] | None:
    """The allow list ``SystemCallFilter=`` lines give (None: no allow list), as systemd parses them."""
    allow: set[str] | None = None
    deny: set[str] = set()
    for value in service.get("SystemCallFilter", []):
        invert = value.startswith("~")
        names = expand(value.lstrip("~").split(), groups)
        if allow is None and not invert:
            allow = names | expand(["@default"], groups)
        elif invert:
            if allow is None:
                deny |= names
            else:
                allow -= names
        else:
            allow = (allow or set()) | names
    if deny:
        raise SystemExit("a deny-list-only SystemCallFilter= is not supported here")
    return allow


def yes(service: dict[str, list[str]], key: str) -> bool:
    values = service.get(key, [])
    return bool(values) and values[-1] not in ("no", "false", "0", "off")


def load_filters(service: dict[str, list[str]]) -> list[str]:
    """Install the seccomp filters of ``service``; returns what was applied, one line each."""
    lib = _libseccomp()
    groups = syscall_groups()
    done: list[str] = []
    err = service.get("SystemCallErrorNumber", ["EPERM"])[-1]
    action = scmp_errno(getattr(errno, err))
    allow = allowed_syscalls(service, groups)
    removed: set[str] = set()
    if yes(service, "ProtectClock"):
        removed |= expand(["@clock"], groups)
    if yes(service, "ProtectKernelModules"):
        removed |= expand(["@module"], groups)
    if yes(service, "ProtectKernelLogs"):
        removed.add("syslog")
    if yes(service, "ProtectHostname"):
        removed |= {"sethostname", "setdomainname"}
    syscall_filter: Filter | None = None  # loaded last, as systemd does: it may refuse seccomp() itself
    if allow is not None:
        syscall_filter = Filter(lib, action)
        for name in sorted(allow - removed):
            syscall_filter.rule(SCMP_ACT_ALLOW, name)
    elif removed:
        f = Filter(lib, SCMP_ACT_ALLOW)
        for name in sorted(removed):
            f.rule(scmp_errno(errno.EPERM), name)
        f.load()
    if yes(service, "MemoryDenyWriteExecute"):
        f = Filter(lib, SCMP_ACT_ALLOW)
        eperm = scmp_errno(errno.EPERM)
        wx = PROT_WRITE | PROT_EXEC
        f.rule(eperm, "mmap", (2, SCMP_CMP_MASKED_EQ, wx, wx))
        f.rule(eperm, "mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
        f.rule(eperm, "pkey_mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
        f.rule(eperm, "shmat", (2, SCMP_CMP_MASKED_EQ, SHM_EXEC, SHM_EXEC))
        f.load()
        done.append("MemoryDenyWriteExecute: W+X mmap, PROT_EXEC mprotect, SHM_EXEC shmat refused")
    families = service.get("RestrictAddressFamilies", [])
    if families:
        ok = {int(getattr(socket, name)) for name in " ".join(families).split()}
        f = Filter(lib, SCMP_ACT_ALLOW)
        for af in range(AF_MAX):
            if af not in ok:
                f.rule(scmp_errno(errno.EAFNOSUPPORT), "socket", (0, SCMP_CMP_EQ, af, 0))
        f.rule(scmp_errno(errno.EAFNOSUPPORT), "socket", (0, SCMP_CMP_GE, AF_MAX, 0))
        f.load()
        done.append(f"RestrictAddressFamilies: {' '.join(families)}")
    if yes(service, "RestrictNamespaces"):
        f = Filter(lib, SCMP_ACT_ALLOW)
        eperm = scmp_errno(errno.EPERM)
        for flag in NAMESPACE_FLAGS:
            f.rule(eperm, "unshare", (0, SCMP_CMP_MASKED_EQ, flag, flag))
            f.rule(eperm, "clone", (0, SCMP_CMP_MASKED_EQ, flag, flag))
            f.rule(eperm, "setns", (1, SCMP_CMP_MASKED_EQ, flag, flag))
        f.rule(eperm, "setns", (1, SCMP_CMP_EQ, 0, 0))
        f.rule(scmp_errno(errno.ENOSYS), "clone3")  # glibc falls back to clone(), whose flags are checked
        f.load()
        done.append("RestrictNamespaces: no namespace may be created or joined")
    extra = Filter(lib, SCMP_ACT_ALLOW)
    eperm = scmp_errno(errno.EPERM)
    if yes(service, "LockPersonality"):
        extra.rule(eperm, "personality", (0, SCMP_CMP_NE, 0, 0))
    if yes(service, "RestrictRealtime"):
        for policy in (SCHED_FIFO, SCHED_RR, SCHED_DEADLINE):
            extra.rule(eperm, "sched_setscheduler", (1, SCMP_CMP_EQ, policy, 0))
    if yes(service, "RestrictSUIDSGID"):
        for bit in (S_ISUID, S_ISGID):
            extra.rule(eperm, "chmod", (1, SCMP_CMP_MASKED_EQ, bit, bit))
            extra.rule(eperm, "fchmod", (1, SCMP_CMP_MASKED_EQ, bit, bit))
            extra.rule(eperm, "fchmodat", (2, SCMP_CMP_MASKED_EQ, bit, bit))
    extra.load()
    done.append("LockPersonality, RestrictRealtime, RestrictSUIDSGID")
    if syscall_filter is not None and allow is not None:
        syscall_filter.load()
        done.append(f"SystemCallFilter: {len(allow - removed)} syscalls allowed, the rest {err}")
    return done


_libc = ctypes.CDLL(None, use_errno=True)


def _call(name: str, *args: object) -> None:
    if getattr(_libc, name)(*args) != 0:
        e = ctypes.get_errno()
        raise OSError(e, f"{name}{args!r}: {os.strerror(e)}")


def mount(src: str | None, target: str, fstype: str | None, flags: int, data: str | None = None) -> None:
    enc = [None if s is None else s.encode() for s in (src, target, fstype, data)]
    _call("mount", enc[0], enc[1], enc[2], ctypes.c_ulong(flags), enc[3])


def mounts() -> list[tuple[str, int]]:
    """(mount point, per-mount flags) from /proc/self/mountinfo, in mount order."""
    out = []
    for line in Path("/proc/self/mountinfo").read_text().splitlines():
        fields = line.split()
        point = fields[4].encode().decode("unicode_escape")
        flags = sum(MOUNT_FLAGS.get(o, 0) for o in fields[5].split(","))
        out.append((point, flags))
    return out


def under(path: str, roots: Iterable[str]) -> bool:
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots)


def set_up_mounts(service: dict[str, list[str]], writable: list[str], interpreter_home: str) -> None:
    flags = CLONE_NEWNS | (CLONE_NEWUTS if yes(service, "ProtectHostname") else 0)
    _call("unshare", ctypes.c_int(flags))
    mount(None, "/", None, MS_REC | MS_PRIVATE)
    for d in writable:
        mount(d, d, None, MS_BIND)
    if service.get("ProtectProc", ["default"])[-1] == "invisible":
        mount("proc", "/proc", "proc", MS_NOSUID | MS_NODEV | MS_NOEXEC, "hidepid=invisible")
    if yes(service, "PrivateTmp"):
        mount("tmpfs", "/var/tmp", "tmpfs", MS_NOSUID | MS_NODEV, "mode=1777")
    if yes(service, "ProtectHome"):
        for home in ("/home", "/root", "/run/user"):
            if not os.path.isdir(home):
                continue
            keep = under(interpreter_home, [home])
            fd = os.open(interpreter_home, os.O_PATH | os.O_DIRECTORY) if keep else -1  # the tmpfs hides it
            mount("tmpfs", home, "tmpfs", MS_NOSUID | MS_NODEV | MS_NOEXEC, "mode=0755")
            if keep:
                os.makedirs(interpreter_home)
                mount(f"/proc/self/fd/{fd}", interpreter_home, None, MS_BIND | MS_REC)
                os.close(fd)
            else:
                os.chmod(home, 0)
    keep_rw = [*writable, "/dev", "/var/tmp"]
    if service.get("ProtectSystem", ["no"])[-1] == "strict" or yes(service, "ProtectKernelTunables"):
        mount("/proc/sys", "/proc/sys", None, MS_BIND)
    for point, mflags in mounts():
        system = service.get("ProtectSystem", ["no"])[-1] == "strict"
        if under(point, keep_rw) or (point == "/proc" or (under(point, ["/proc"]) and point != "/proc/sys")):
            continue
        if system or under(point, ["/sys", "/proc/sys"]):
            mount(None, point, None, MS_REMOUNT | MS_BIND | MS_RDONLY | mflags)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("unit", type=Path)
    p.add_argument("--writable", action="append", default=[], help="a directory left writable (repeatable)")
    p.add_argument("--user", type=int, required=True, help="uid standing in for User=")
    p.add_argument("--group", type=int, help="gid standing in for Group= (default: the uid)")
    p.add_argument("--workdir", required=True, help="directory standing in for WorkingDirectory=")
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        p.error("the command follows --")
    at = argv.index("--")
    args, command = p.parse_args(argv[:at]), argv[at + 1 :]
    service = read_service(args.unit)
    writable = [os.path.realpath(d) for d in args.writable]
    interpreter_home = os.path.dirname(os.path.dirname(os.path.realpath(sys.executable)))
    set_up_mounts(service, writable, interpreter_home)
    env = dict(os.environ)
    for value in service.get("Environment", []):
        for word in shlex.split(value):
            key, _, val = word.partition("=")
            env[key] = val
    env["HOME"] = args.workdir
    if "LimitNOFILE" in service:
        n = int(service["LimitNOFILE"][-1])
        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))
    os.umask(int(service.get("UMask", ["0022"])[-1], 8))
    os.chdir(args.workdir)
    if not service.get("CapabilityBoundingSet"):  # empty: every capability dropped from the bounding set
        last = int(Path("/proc/sys/kernel/cap_last_cap").read_text())
        for cap in range(last + 1):
            _call("prctl", ctypes.c_int(PR_CAPBSET_DROP), ctypes.c_ulong(cap), ctypes.c_ulong(0),
                  ctypes.c_ulong(0), ctypes.c_ulong(0))  # fmt: skip
    gid = args.user if args.group is None else args.group
    os.setgroups([])
    os.setgid(gid)
    os.setuid(args.user)  # permitted, effective and ambient capabilities go with uid 0
    if yes(service, "NoNewPrivileges"):
        _call("prctl", ctypes.c_int(PR_SET_NO_NEW_PRIVS), ctypes.c_ulong(1), ctypes.c_ulong(0),
              ctypes.c_ulong(0), ctypes.c_ulong(0))  # fmt: skip
    for line in load_filters(service):
        print(f"unit_sandbox: {line}", file=sys.stderr)
    os.execvpe(command[0], command, env)


if __name__ == "__main__":
    main()
