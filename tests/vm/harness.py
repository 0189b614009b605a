"""Run a command as root inside a throwaway QEMU VM that has a real SocketCAN ``vcan0``.

The development and CI machines run a kernel without CAN support, so the vcan tests run inside
a software-emulated (``-accel tcg``) QEMU guest booted with Debian's ``linux-image-amd64``
kernel. The guest:

* boots a tiny initramfs (static busybox as ``/init`` plus the virtio/9p/CAN modules),
  which is built once and cached under ``~/.cache/ppf-driver-vm/<kernel-version>/``;
* has no network device at all (``-nodefaults -nic none``);
* mounts the host's root filesystem **read-only** over 9p and chroots into it, with fresh
  ``/proc``, ``/sys``, ``/dev``, ``/dev/pts`` and tmpfs on ``/tmp``, ``/run`` and ``/dev/shm``;
* loads can, can-raw, can-dev and vcan and brings ``vcan0`` up;
* mounts a **writable** 9p share of a host directory (``out_dir``) at ``/run/vmout`` and exports
  its path as ``$VM_OUT_DIR``, which is the way to get files (e.g. candump logs) back out;
* runs the command in ``cwd`` (default: the root of this checkout), prints a marker line with
  its exit status on the console and powers off.

The console (serial port on QEMU's stdout) is the only channel back; ``run_in_vm`` returns
everything the guest printed and the exit status parsed from the marker line.

Usage::

    from tests.vm.harness import run_in_vm
    res = run_in_vm([".venv/bin/python", "-m", "pytest", "-m", "vcan", "tests/vcan",
                     "-p", "no:cacheprovider"], out_dir="/tmp/vmout")
    print(res.output); assert res.returncode == 0
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import lzma
import os
import re
import secrets
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Literal

__all__ = [
    "MODULES",
    "VmError",
    "VmPrerequisites",
    "VmResult",
    "build_initramfs",
    "ensure_prerequisites",
    "find_prerequisites",
    "run_in_vm",
]

REPO_ROOT = Path(__file__).resolve().parents[2]

#: Kernel modules loaded by the guest's init, in this order (dependencies found in modules.dep
#: are inserted before the module that needs them).
MODULES: tuple[str, ...] = (
    "virtio_ring",
    "virtio",
    "virtio_pci_legacy_dev",
    "virtio_pci_modern_dev",
    "virtio_pci",
    "netfs",
    "fscache",
    "9pnet",
    "9pnet_virtio",
    "9p",
    "can",
    "can-raw",
    "can-dev",
    "vcan",
)

#: Exit status reported when the harness killed QEMU because of the timeout (like timeout(1)).
RC_TIMEOUT = 124
#: Exit status reported when the guest ended without printing the exit marker (boot failure,
#: kernel panic, QEMU error ...).
RC_NO_MARKER = 125

GUEST_OUT_DIR = "/run/vmout"
#: Directories the guest covers with a fresh tmpfs (a checkout under one of them is shared
#: separately so that it stays visible).
_TMPFS_DIRS = ("/tmp", "/run", "/dev/shm")

DEFAULT_GUEST_ENV: dict[str, str] = {
    "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
    "HOME": "/tmp/home",
    "TERM": "dumb",
    "LANG": "C.UTF-8",
    "PYTHONDONTWRITEBYTECODE": "1",
    "PYTHONUNBUFFERED": "1",
    "HYPOTHESIS_STORAGE_DIRECTORY": "/tmp/hypothesis",
    # numba's cache on the guest's tmpfs: the compiled controller backend compiles once per
    # VM run (about 2.5 min under emulation; tests/conftest.py does it before the first
    # test) and every service a test starts loads it (the host's tree is read-only here)
    "NUMBA_CACHE_DIR": "/tmp/numba-cache",
    "PPF_IN_VM": "1",
    "VM_OUT_DIR": GUEST_OUT_DIR,
}

_PKG_HINT = "qemu-system-x86 linux-image-amd64 busybox-static"


class VmError(RuntimeError):
    """The VM could not be set up (missing prerequisites, bad initramfs ...)."""


@dataclasses.dataclass(frozen=True)
class VmResult:
    """Outcome of :func:`run_in_vm`.

    ``output`` is everything the guest printed on its console (``\\r\\n`` normalised to
    ``\\n``), including the harness' own marker lines and any harness messages such as the
    timeout notice. ``returncode`` is the command's exit status, :data:`RC_TIMEOUT` if QEMU was
    killed on timeout, or :data:`RC_NO_MARKER` if the guest never reported a status.
    """

    returncode: int
    output: str
    duration_s: float
    timed_out: bool = False
    boot_s: float | None = None  #: time from QEMU start until the command started

    @property
    def command_output(self) -> str:
        """What the command printed: the console text between the begin and exit markers."""
        m = re.search(
            r"^@@PPF_VM_BEGIN [0-9a-f]+@@\n(.*?)^@@PPF_VM_EXIT [0-9a-f]+ rc=",
            self.output,
            re.S | re.M,
        )
        if m:
            return m.group(1)
        m = re.search(r"^@@PPF_VM_BEGIN [0-9a-f]+@@\n(.*)", self.output, re.S | re.M)
        return m.group(1) if m else ""


@dataclasses.dataclass(frozen=True)
class VmPrerequisites:
    qemu: Path
    kernel: Path
    kernel_version: str
    modules_dir: Path
    busybox: Path


# --------------------------------------------------------------------------------------------
# Prerequisites
# --------------------------------------------------------------------------------------------


def _is_static_elf(path: Path) -> bool:
    """True if ``path`` is an ELF executable without a program interpreter (statically linked)."""
    try:
        data = path.read_bytes()
    except OSError:
        return False
    if data[:4] != b"\x7fELF" or data[4] != 2:  # 64-bit only
        return False
    endian: Literal["little", "big"] = "little" if data[5] == 1 else "big"
    phoff = int.from_bytes(data[0x20:0x28], endian)
    phentsize = int.from_bytes(data[0x36:0x38], endian)
    phnum = int.from_bytes(data[0x38:0x3A], endian)
    for i in range(phnum):
        off = phoff + i * phentsize
        if int.from_bytes(data[off : off + 4], endian) == 3:  # PT_INTERP
            return False
    return True


def _find_vcan(modules_dir: Path) -> Path | None:
    for suffix in (".ko", ".ko.xz", ".ko.zst", ".ko.gz"):
        p = modules_dir / "kernel" / "drivers" / "net" / "can" / f"vcan{suffix}"
        if p.exists():
            return p
    return None


def _version_key(v: str) -> list[int | str]:
    return [int(x) if x.isdigit() else x for x in re.split(r"[.\-+]", v)]


def _find_kernel() -> tuple[Path, str, Path] | str:
    """Find a kernel image whose /lib/modules/<version> has vcan; returns a reason if none."""
    wanted = os.environ.get("PPF_VM_KERNEL_VERSION")
    kernel_override = os.environ.get("PPF_VM_KERNEL")
    candidates: list[tuple[Path, str, Path]] = []
    for mod_root in (Path("/lib/modules"), Path("/usr/lib/modules")):
        if not mod_root.is_dir():
            continue
        for d in sorted(mod_root.iterdir()):
            if wanted and d.name != wanted:
                continue
            if _find_vcan(d) is None or not (d / "modules.dep").exists():
                continue
            if kernel_override:
                image = Path(kernel_override)
            else:
                image = Path("/boot") / f"vmlinuz-{d.name}"
                if not image.exists() and (d / "vmlinuz").exists():
                    image = d / "vmlinuz"
            if image.exists():
                candidates.append((image, d.name, d))
    if not candidates:
        return (
            "no kernel with vcan found (need /boot/vmlinuz-<ver> and "
            "/lib/modules/<ver>/kernel/drivers/net/can/vcan.ko; Debian package linux-image-amd64)"
        )
    candidates.sort(key=lambda c: _version_key(c[1]))
    return candidates[-1]


def find_prerequisites() -> tuple[VmPrerequisites | None, list[str]]:
    """Look for QEMU, a vcan-capable kernel and a static busybox.

    Returns ``(prerequisites, [])`` when everything is there, else ``(None, missing)`` where
    ``missing`` lists human-readable reasons.
    """
    missing: list[str] = []
    qemu_s = os.environ.get("PPF_VM_QEMU") or shutil.which("qemu-system-x86_64")
    if not qemu_s:
        missing.append("qemu-system-x86_64 not found (Debian package qemu-system-x86)")
    busybox: Path | None = None
    for cand in (os.environ.get("PPF_VM_BUSYBOX"), "/bin/busybox", "/usr/bin/busybox"):
        if cand and _is_static_elf(Path(cand)):
            busybox = Path(cand)
            break
    if busybox is None:
        missing.append("no statically linked busybox (Debian package busybox-static)")
    kernel = _find_kernel()
    if isinstance(kernel, str):
        missing.append(kernel)
    elif not os.access(kernel[0], os.R_OK):
        missing.append(
            f"kernel image {kernel[0]} is not readable (run as root, or copy it and "
            "set PPF_VM_KERNEL)"
        )
    if missing or busybox is None or qemu_s is None or isinstance(kernel, str):
        return None, missing
    return VmPrerequisites(Path(qemu_s), kernel[0], kernel[1], kernel[2], busybox), []


def ensure_prerequisites(*, install: bool = True, quiet: bool = False) -> VmPrerequisites:
    """Return the prerequisites, installing the Debian packages first if allowed.

    Installation runs ``tests/vm/setup.sh`` and is attempted only when ``install`` is true and
    we are root. Raises :class:`VmError` saying what is missing otherwise.
    """
    pre, missing = find_prerequisites()
    if pre is not None:
        return pre
    if install and os.geteuid() == 0 and shutil.which("apt-get"):
        setup = Path(__file__).with_name("setup.sh")
        out = None if not quiet else subprocess.DEVNULL
        subprocess.run(["sh", str(setup)], check=False, stdout=out, stderr=out)
        pre, missing = find_prerequisites()
        if pre is not None:
            return pre
    raise VmError(
        "VM prerequisites missing:\n  - "
        + "\n  - ".join(missing)
        + f"\nInstall them as root with: sh tests/vm/setup.sh  (apt-get install {_PKG_HINT})"
    )


# --------------------------------------------------------------------------------------------
# initramfs
# --------------------------------------------------------------------------------------------

_INIT_SCRIPT = r"""#!/bin/busybox sh
# ppf-driver VM harness init (generated by tests/vm/harness.py)
/bin/busybox mkdir -p /proc /sys /dev /newroot /ctl /sbin /usr/bin /usr/sbin
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev 2>/dev/null
say() { echo "[vm-init] $*"; }
for m in $(cat /modules.order); do
    insmod "/modules/$m" || say "insmod $m failed"
done
if ! mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 ppfctl /ctl; then
    say "cannot mount control share"; poweroff -f
fi
. /ctl/vm.conf
B="@@PPF_VM_BEGIN $NONCE@@"
E="@@PPF_VM_EXIT $NONCE"
fail() { say "$*"; echo "$E rc=$RC_SETUP@@"; sync; poweroff -f; sleep 5; }
mount -t 9p -o "trans=virtio,version=9p2000.L,msize=512000,ro,$ROOT_CACHE" hostroot /newroot \
    || fail "cannot mount host root over 9p"
mount -t proc proc /newroot/proc || fail "mount proc"
mount -t sysfs sysfs /newroot/sys || fail "mount sys"
mount -t devtmpfs devtmpfs /newroot/dev || fail "mount dev"
mount -t tmpfs -o mode=1777 tmpfs /newroot/tmp || fail "mount tmp"
mount -t tmpfs -o mode=755 tmpfs /newroot/run || fail "mount run"
mkdir -p /newroot/dev/shm /newroot/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm || fail "mount shm"
mount -t devpts devpts /newroot/dev/pts 2>/dev/null
mkdir -p /newroot/tmp/home /newroot/run/ppf-vm /newroot/run/vmout
if [ -n "$CWD_SHARE" ]; then
    mkdir -p "/newroot$CWD_SHARE"
    mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,ro ppfcwd "/newroot$CWD_SHARE" \
        || fail "cannot mount checkout share"
fi
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 ppfout /newroot/run/vmout \
    || fail "cannot mount the output share"
cp /ctl/cmd.sh /newroot/run/ppf-vm/cmd.sh
ip link set lo up
if [ -x /newroot/usr/sbin/ip ] || [ -x /newroot/sbin/ip ] || [ -x /newroot/bin/ip ]; then
    IPC="chroot /newroot ip"
else
    IPC="ip"
fi
$IPC link add dev vcan0 type vcan || ip link add dev vcan0 type vcan || fail "vcan0: add failed"
$IPC link set up vcan0 || fail "vcan0: set up failed"
echo "$B"
env -i chroot /newroot /bin/sh /run/ppf-vm/cmd.sh </dev/null
rc=$?
sync
echo ""
echo "$E rc=$rc@@"
sync
umount /newroot/run/vmout 2>/dev/null
poweroff -f
sleep 10
"""


def _newc_entry(name: str, mode: int, data: bytes = b"", ino: int = 0) -> bytes:
    fields = [ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(name) + 1, 0]
    hdr = b"070701" + b"".join(f"{v:08x}".encode() for v in fields)
    out = hdr + name.encode() + b"\0"
    out += b"\0" * ((4 - len(out) % 4) % 4)
    out += data
    out += b"\0" * ((4 - len(data) % 4) % 4)
    return out


def _resolve_modules(modules_dir: Path, wanted: Sequence[str]) -> list[Path]:
    """Module files (relative to ``modules_dir``) for ``wanted``, dependencies first."""
    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in (modules_dir / "modules.dep").read_text().splitlines():
        if ":" not in line:
            continue
        mod, _, rest = line.partition(":")
        deps[mod] = rest.split()
        base = Path(mod).name.split(".ko")[0]
        by_name[base.replace("-", "_")] = mod
    builtin: set[str] = set()
    bfile = modules_dir / "modules.builtin"
    if bfile.exists():
        for line in bfile.read_text().splitlines():
            builtin.add(Path(line).name.split(".ko")[0].replace("-", "_"))
    order: list[str] = []

    def add(mod: str) -> None:
        if mod in order:
            return
        for d in reversed(deps.get(mod, [])):
            add(d)
        order.append(mod)

    for name in wanted:
        key = name.replace("-", "_")
        if key in by_name:
            add(by_name[key])
        elif key not in builtin:
            raise VmError(f"kernel module {name} not found in {modules_dir}/modules.dep")
    return [Path(m) for m in order]


def _read_module(path: Path) -> bytes:
    """Module contents, decompressed (busybox insmod wants plain ELF)."""
    data = path.read_bytes()
    name = path.name
    if name.endswith(".xz"):
        return lzma.decompress(data)
    if name.endswith(".gz"):
        import gzip

        return gzip.decompress(data)
    if name.endswith(".zst"):
        zstd = shutil.which("zstd")
        if not zstd:
            raise VmError(f"{path} is zstd-compressed and zstd is not installed")
        return subprocess.run([zstd, "-dc", str(path)], check=True, capture_output=True).stdout
    return data


def _cache_root() -> Path:
    env = os.environ.get("PPF_VM_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "ppf-driver-vm"


def build_initramfs(pre: VmPrerequisites, *, force: bool = False) -> Path:
    """Build (or reuse from the cache) the initramfs for ``pre.kernel_version``."""
    mods = _resolve_modules(pre.modules_dir, MODULES)
    busybox = pre.busybox.read_bytes()
    h = hashlib.sha256()
    h.update(_INIT_SCRIPT.encode())
    h.update(hashlib.sha256(busybox).digest())
    for m in mods:
        st = (pre.modules_dir / m).stat()
        h.update(f"{m}:{st.st_size}:{st.st_mtime_ns}".encode())
    key = h.hexdigest()[:16]
    cache_dir = _cache_root() / pre.kernel_version
    target = cache_dir / f"initramfs-{key}.cpio"
    if target.exists() and not force:
        return target
    cache_dir.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    ino = 1
    dirs = [
        "bin",
        "sbin",
        "usr",
        "usr/bin",
        "usr/sbin",
        "proc",
        "sys",
        "dev",
        "newroot",
        "ctl",
        "modules",
        "tmp",
    ]
    for d in dirs:
        buf.write(_newc_entry(d, 0o040755, ino=ino))
        ino += 1
    buf.write(_newc_entry("bin/busybox", 0o100755, busybox, ino=ino))
    ino += 1
    buf.write(_newc_entry("init", 0o100755, _INIT_SCRIPT.encode(), ino=ino))
    ino += 1
    names: list[str] = []
    for m in mods:
        fname = m.name.split(".ko")[0] + ".ko"
        names.append(fname)
        buf.write(
            _newc_entry(f"modules/{fname}", 0o100644, _read_module(pre.modules_dir / m), ino=ino)
        )
        ino += 1
    buf.write(_newc_entry("modules.order", 0o100644, ("\n".join(names) + "\n").encode(), ino=ino))
    buf.write(_newc_entry("TRAILER!!!", 0))
    fd, tmp = tempfile.mkstemp(dir=cache_dir, prefix=".initramfs-")
    with os.fdopen(fd, "wb") as f:
        f.write(buf.getvalue())
    os.replace(tmp, target)
    for old in cache_dir.glob("initramfs-*.cpio"):  # drop stale builds of older harness versions
        if old != target:
            with contextlib.suppress(OSError):
                old.unlink()
    return target


def _pvh_kernel(pre: VmPrerequisites) -> Path | None:
    """The uncompressed ELF ``vmlinux`` of ``pre.kernel``, for QEMU's PVH direct boot.

    Decompressing a bzImage under TCG emulation takes about 4 s of every boot; QEMU boots an
    ELF kernel with a PVH entry point (``CONFIG_PVH=y``, as in Debian's kernels) directly. The
    image is extracted once into the cache. Returns None if that is not possible.
    """
    if os.environ.get("PPF_VM_NO_PVH") == "1":
        return None
    config = Path("/boot") / f"config-{pre.kernel_version}"
    if not config.exists() or "CONFIG_PVH=y" not in config.read_text(errors="replace"):
        return None
    st = pre.kernel.stat()
    cache_dir = _cache_root() / pre.kernel_version
    target = cache_dir / f"vmlinux-{st.st_size}-{st.st_mtime_ns}"
    if target.exists():
        return target
    data = pre.kernel.read_bytes()
    if data[:4] == b"\x7fELF":
        return pre.kernel
    elf: bytes | None = None
    i = data.find(b"\xfd7zXZ\x00")
    if i >= 0:
        with contextlib.suppress(lzma.LZMAError):
            elf = lzma.LZMADecompressor().decompress(data[i:])
    if elf is None:
        i = data.find(b"\x1f\x8b\x08\x00")
        if i >= 0:
            import zlib

            with contextlib.suppress(zlib.error):
                elf = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(data[i:])
    if not elf or elf[:4] != b"\x7fELF":
        return None
    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, prefix=".vmlinux-")
    with os.fdopen(fd, "wb") as f:
        f.write(elf)
    os.replace(tmp, target)
    for old in cache_dir.glob("vmlinux-*"):
        if old != target:
            with contextlib.suppress(OSError):
                old.unlink()
    return target


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def _shell_command(command: Sequence[str] | str) -> str:
    if isinstance(command, str):
        return command
    if not command:
        raise ValueError("empty command")
    return shlex.join(list(command))


def _write_control(
    ctl: Path,
    *,
    nonce: str,
    command: Sequence[str] | str,
    cwd: str,
    env: Mapping[str, str],
    cwd_share: str | None,
    root_cache: str,
) -> None:
    for k in env:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            raise ValueError(f"bad environment variable name: {k!r}")
    lines = ["# generated by tests/vm/harness.py"]
    lines += [f"export {k}={shlex.quote(str(v))}" for k, v in env.items()]
    lines.append(f"cd {shlex.quote(cwd)} || exit 126")
    lines.append(_shell_command(command))
    (ctl / "cmd.sh").write_text("\n".join(lines) + "\n")
    conf = [
        f"NONCE={nonce}",
        f"RC_SETUP={RC_NO_MARKER}",
        f"CWD_SHARE={shlex.quote(cwd_share or '')}",
        f"ROOT_CACHE={shlex.quote(root_cache)}",
    ]
    (ctl / "vm.conf").write_text("\n".join(conf) + "\n")


def _default_bios() -> str:
    """qboot boots faster than SeaBIOS and prints nothing; fall back to QEMU's default."""
    for p in ("/usr/share/qemu/qboot.rom", "/usr/share/qemu/qboot.bin"):
        if os.path.exists(p):
            return p
    return ""


def _under(path: str, parent: str) -> bool:
    return path == parent or path.startswith(parent.rstrip("/") + "/")


def run_in_vm(
    command: list[str] | str,
    *,
    timeout_s: float = 900,
    cwd: str | None = None,
    env: dict[str, str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    memory_mib: int = 3072,
    cpus: int = 2,
    echo: Callable[[str], None] | None = None,
    install: bool = False,
) -> VmResult:
    """Run ``command`` as root inside a throwaway QEMU VM with ``vcan0`` up.

    :param command: argv list (shell-quoted for you) or a shell command string (run by the
        host's ``/bin/sh`` inside the guest's chroot).
    :param timeout_s: wall-clock limit for the whole VM (boot + command + power-off); QEMU is
        killed when it is reached and the result has ``returncode == RC_TIMEOUT``.
    :param cwd: working directory in the guest (a host path; default: this checkout's root).
    :param env: extra environment variables for the command, on top of
        :data:`DEFAULT_GUEST_ENV` (the host's environment is *not* passed on).
    :param out_dir: host directory shared writable at ``$VM_OUT_DIR`` (``/run/vmout``) in the
        guest; default: a temporary directory that is removed afterwards.
    :param echo: called with each chunk of console output as it arrives (e.g.
        ``sys.stdout.write``) for live progress.
    :param install: install missing Debian packages (as root) before giving up.
    """
    pre = ensure_prerequisites(install=install)
    initrd = build_initramfs(pre)
    kernel = _pvh_kernel(pre) or pre.kernel
    cwd_s = os.path.abspath(cwd if cwd is not None else str(REPO_ROOT))
    cwd_real = os.path.realpath(cwd_s)
    cwd_share = None
    for d in _TMPFS_DIRS:
        if _under(cwd_real, d):  # hidden by the guest's tmpfs: share it on its own
            cwd_share = cwd_real
            cwd_s = cwd_real
    guest_env = dict(DEFAULT_GUEST_ENV)
    if env:
        guest_env.update({k: str(v) for k, v in env.items()})

    security = "passthrough" if os.geteuid() == 0 else "none"
    nonce = secrets.token_hex(8)
    with contextlib.ExitStack() as stack:
        ctl = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ppf-vm-ctl-")))
        if out_dir is None:
            out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ppf-vm-out-")))
        else:
            out = Path(out_dir).resolve()
            out.mkdir(parents=True, exist_ok=True)
        _write_control(
            ctl,
            nonce=nonce,
            command=command,
            cwd=cwd_s,
            env=guest_env,
            cwd_share=cwd_share,
            root_cache=os.environ.get("PPF_VM_ROOT_CACHE", "cache=loose"),
        )
        append = (
            "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init mitigations=off "
            "8250.nr_uarts=1 tsc=reliable no_timer_check"
        )
        args = [
            str(pre.qemu),
            "-accel",
            "tcg,thread=multi",
            "-machine",
            "pc",
            "-cpu",
            "max",
            "-smp",
            str(cpus),
            "-m",
            str(memory_mib),
            "-nodefaults",
            "-no-user-config",
            "-nographic",
            "-nic",
            "none",
            "-no-reboot",
            "-chardev",
            "stdio,id=con0,signal=off",
            "-serial",
            "chardev:con0",
            "-kernel",
            str(kernel),
            "-initrd",
            str(initrd),
            "-append",
            append,
            "-fsdev",
            f"local,id=fsroot,path=/,security_model={security},readonly=on,multidevs=remap",
            "-device",
            "virtio-9p-pci,fsdev=fsroot,mount_tag=hostroot",
            "-fsdev",
            f"local,id=fsctl,path={ctl},security_model={security},readonly=on",
            "-device",
            "virtio-9p-pci,fsdev=fsctl,mount_tag=ppfctl",
            "-fsdev",
            f"local,id=fsout,path={out},security_model={security}",
            "-device",
            "virtio-9p-pci,fsdev=fsout,mount_tag=ppfout",
        ]
        bios = os.environ.get("PPF_VM_BIOS", _default_bios())
        if bios:
            args += ["-bios", bios]
        if cwd_share:
            args += [
                "-fsdev",
                f"local,id=fscwd,path={cwd_share},security_model={security},"
                "readonly=on,multidevs=remap",
                "-device",
                "virtio-9p-pci,fsdev=fscwd,mount_tag=ppfcwd",
            ]
        return _run_qemu(args, nonce=nonce, timeout_s=timeout_s, echo=echo)


def _run_qemu(
    args: list[str], *, nonce: str, timeout_s: float, echo: Callable[[str], None] | None
) -> VmResult:
    chunks: list[str] = []
    begin_at: list[float] = []
    begin_marker = f"@@PPF_VM_BEGIN {nonce}@@"
    t0 = time.monotonic()
    proc = subprocess.Popen(
        args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    assert proc.stdout is not None
    stdout = proc.stdout

    def reader() -> None:
        dec = io.IncrementalNewlineDecoder(None, translate=True)
        tail = ""
        while True:
            data = os.read(stdout.fileno(), 65536)
            if not data:
                break
            text = dec.decode(data.decode("utf-8", "replace"))
            chunks.append(text)
            if not begin_at:
                tail = (tail + text)[-4096:]
                if begin_marker in tail:
                    begin_at.append(time.monotonic())
            if echo is not None:
                with contextlib.suppress(Exception):
                    echo(text)
        rest = dec.decode("", final=True)
        if rest:
            chunks.append(rest)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    timed_out = False
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()
        proc.wait()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    th.join(timeout=10)
    duration = time.monotonic() - t0
    output = "".join(chunks)
    boot_s = begin_at[0] - t0 if begin_at else None
    if timed_out:
        msg = f"\n[vm harness] TIMEOUT after {timeout_s:.0f} s: QEMU killed\n"
        output += msg
        if echo is not None:
            echo(msg)
        return VmResult(RC_TIMEOUT, output, duration, timed_out=True, boot_s=boot_s)
    found = re.findall(rf"^@@PPF_VM_EXIT {nonce} rc=(\d+)@@$", output, re.M)
    if found:
        return VmResult(int(found[-1]), output, duration, boot_s=boot_s)
    msg = (
        f"\n[vm harness] guest ended without an exit marker (QEMU exit status {proc.returncode})\n"
    )
    if echo is not None:
        echo(msg)
    return VmResult(RC_NO_MARKER, output + msg, duration, boot_s=boot_s)


if __name__ == "__main__":  # pragma: no cover - convenience: python -m tests.vm.harness
    p, miss = find_prerequisites()
    print(p if p else "missing:\n  " + "\n  ".join(miss))
    sys.exit(0 if p else 1)
