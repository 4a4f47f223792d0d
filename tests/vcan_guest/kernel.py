"""Prepare the guest: a Debian kernel, the modules the guest needs, and a busybox initramfs.

Everything lands in one cache folder (default ``<repo>/.cache/vcan-guest/``, gitignored)::

    <cache>/<kernel package>-<recipe>/vmlinuz         the kernel image, unpacked from the .deb
    <cache>/<kernel package>-<recipe>/initramfs.cpio  busybox + /init + the .ko files, in order
    <cache>/<kernel package>-<recipe>/READY           written last: the folder is complete

``<recipe>`` hashes what goes into the initramfs (``init.sh``, the module list, this file), so
an edit to any of them builds a fresh folder instead of booting a stale one.

Preparing is idempotent and reuses a complete folder without touching the network. The
modules are taken from Debian's ``linux-image-<abi>-amd64`` (the package that the meta package
``linux-image-amd64`` depends on), fetched with ``apt-get download`` and unpacked with
``dpkg-deb``: nothing is installed on the host. Dependencies between modules are read from each
module's own ``.modinfo`` section (the .deb ships no ``modules.dep``, and kmod is not needed);
compressed modules (``.ko.xz``, ``.ko.gz``, ``.ko.zst``) are decompressed here because the
guest's busybox ``insmod`` loads plain ELF files only.
"""

from __future__ import annotations

import fcntl
import gzip
import hashlib
import lzma
import os
import re
import shutil
import struct
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import VcanGuestError

#: The modules the guest must load, by module name; their dependencies follow automatically.
#: virtio + 9p mount the host's root, overlay makes it writable in guest RAM only, and the
#: CAN stack gives SocketCAN with vcan (can_dev for the netlink ``type vcan`` support code).
ROOT_MODULES = (
    "virtio_pci",
    "9pnet_virtio",
    "9p",
    "overlay",
    "can",
    "can_raw",
    "can_dev",
    "vcan",
)

_META_PACKAGE = "linux-image-amd64"
_BUSYBOX_CANDIDATES = ("/bin/busybox", "/usr/bin/busybox")
_INIT_TEMPLATE = Path(__file__).with_name("init.sh")


@dataclass(frozen=True)
class PreparedKernel:
    """A complete cache folder: what :func:`~tests.vcan_guest.guest.run_pytest` boots."""

    folder: Path
    vmlinuz: Path
    initramfs: Path
    package: str


def default_cache_dir() -> Path:
    """``$AMDRIVE_VCAN_CACHE`` or ``<repo>/.cache/vcan-guest``."""
    env = os.environ.get("AMDRIVE_VCAN_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".cache" / "vcan-guest"


def find_prepared(cache_dir: Path | None = None) -> PreparedKernel | None:
    """Return the newest complete cache entry, or None. Never touches the network."""
    cache_dir = cache_dir or default_cache_dir()
    if not cache_dir.is_dir():
        return None
    pattern = f"*-{recipe_hash()}/READY"
    ready = sorted((p.parent for p in cache_dir.glob(pattern)), key=lambda p: p.stat().st_mtime)
    if not ready:
        return None
    folder = ready[-1]
    return PreparedKernel(
        folder=folder,
        vmlinuz=folder / "vmlinuz",
        initramfs=folder / "initramfs.cpio",
        package=folder.name.removesuffix(f"-{recipe_hash()}"),
    )


def recipe_hash() -> str:
    """12 hex digits over everything that shapes the initramfs besides the kernel package."""
    digest = hashlib.sha256()
    for part in (_INIT_TEMPLATE.read_bytes(), Path(__file__).read_bytes(), *ROOT_MODULES):
        digest.update(part if isinstance(part, bytes) else part.encode())
        digest.update(b"\0")
    return digest.hexdigest()[:12]


def prepare(cache_dir: Path | None = None, *, package: str | None = None) -> PreparedKernel:
    """Fetch and unpack the kernel and build the initramfs, unless already cached.

    Parameters
    ----------
    cache_dir
        Cache folder; default :func:`default_cache_dir`.
    package
        Versioned kernel package (``linux-image-6.1.0-58-amd64``); default: what
        ``linux-image-amd64`` depends on, or the newest cached one when apt cannot tell.

    Raises
    ------
    VcanGuestError
        A tool is missing (apt-get, dpkg-deb, busybox-static) or a step fails.
    """
    cache_dir = cache_dir or default_cache_dir()
    if package is None:
        cached = find_prepared(cache_dir)
        if cached is not None:
            return cached
        package = resolve_kernel_package()
    folder = cache_dir / f"{package}-{recipe_hash()}"
    if (folder / "READY").is_file():
        return _prepared(folder, package)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with _locked(cache_dir / ".lock"):
        if (folder / "READY").is_file():  # another process prepared it while we waited
            return _prepared(folder, package)
        busybox = _find_busybox()
        with tempfile.TemporaryDirectory(dir=cache_dir, prefix=".prepare-") as tmp_name:
            tmp = Path(tmp_name)
            deb = _download(package, tmp)
            tree = tmp / "tree"
            _run(["dpkg-deb", "-x", str(deb), str(tree)], "unpack the kernel package")
            deb.unlink()  # 70 MB we no longer need
            vmlinuz = _single(tree.glob("boot/vmlinuz-*"), "boot/vmlinuz-* in the package")
            moddir = _single(tree.glob("lib/modules/*"), "lib/modules/<version> in the package")
            modules = resolve_modules(moddir, ROOT_MODULES)
            staging = tmp / "out"
            staging.mkdir()
            shutil.copyfile(vmlinuz, staging / "vmlinuz")
            build_initramfs(staging / "initramfs.cpio", busybox, modules)
            (staging / "READY").write_text(f"{package}\n{moddir.name}\n")
            if folder.exists():
                shutil.rmtree(folder)
            staging.rename(folder)
        for stale in cache_dir.glob("*/READY"):  # folders of older recipes
            if stale.parent != folder:
                shutil.rmtree(stale.parent, ignore_errors=True)
    return _prepared(folder, package)


def resolve_kernel_package() -> str:
    """The versioned image package behind ``linux-image-amd64`` (``apt-cache depends``)."""
    out = _run(["apt-cache", "depends", _META_PACKAGE], f"ask apt about {_META_PACKAGE}")
    match = re.search(r"Depends:\s*(linux-image-\S+-amd64)\b", out)
    if match is None:
        raise VcanGuestError(f"apt-cache depends {_META_PACKAGE}: no linux-image-*-amd64 in\n{out}")
    return match.group(1)


@dataclass(frozen=True)
class Module:
    """One kernel module: its name, file, and the names it depends on."""

    name: str
    path: Path
    depends: tuple[str, ...]


def resolve_modules(moddir: Path, roots: tuple[str, ...]) -> list[Module]:
    """The modules ``roots`` need, dependencies first (the order to ``insmod`` them).

    A root that the kernel has built in (``modules.builtin``) is left out; a root or a
    dependency with neither a file nor a built-in entry is an error.
    """
    files = {}
    for path in moddir.rglob("*.ko*"):
        if re.search(r"\.ko(\.xz|\.gz|\.zst)?$", path.name):
            files[_normalize(path.name.split(".ko")[0])] = path
    builtin = set()
    builtin_list = moddir / "modules.builtin"
    if builtin_list.is_file():
        for line in builtin_list.read_text().split():
            builtin.add(_normalize(Path(line).name.split(".ko")[0]))
    order: list[Module] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        name = _normalize(name)
        if name in seen or name in builtin:
            return
        if name in chain:
            raise VcanGuestError(f"module dependency cycle: {' -> '.join((*chain, name))}")
        path = files.get(name)
        if path is None:
            raise VcanGuestError(
                f"kernel module {name!r} (needed by {' -> '.join(chain) or 'the guest'}) "
                f"is neither in {moddir} nor built in"
            )
        info = modinfo(read_module(path))
        depends = tuple(d for d in info.get("depends", "").split(",") if d)
        for dep in depends:
            visit(dep, (*chain, name))
        seen.add(name)
        order.append(Module(name=name, path=path, depends=depends))

    for root in roots:
        visit(root, ())
    return order


def read_module(path: Path) -> bytes:
    """The plain ELF bytes of a module file, decompressing .xz/.gz/.zst."""
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(data)
    if path.name.endswith(".gz"):
        return gzip.decompress(data)
    if path.name.endswith(".zst"):
        if shutil.which("zstd") is None:
            raise VcanGuestError(f"{path.name} is zstd-compressed: install zstd")
        return subprocess.run(["zstd", "-dc", str(path)], check=True, capture_output=True).stdout
    return data


def modinfo(elf: bytes) -> dict[str, str]:
    """The ``key=value`` pairs of a module's ``.modinfo`` section (ELF64 little-endian).

    Raises
    ------
    VcanGuestError
        Not an ELF64 LE object, or no ``.modinfo`` section.
    """
    if elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        raise VcanGuestError("not an ELF64 little-endian kernel module")
    (shoff,) = struct.unpack_from("<Q", elf, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x3A)

    def header(index: int) -> tuple[int, int, int]:
        name, _type, _flags, _addr, offset, size = struct.unpack_from(
            "<IIQQQQ", elf, shoff + index * shentsize
        )
        return name, offset, size

    _, strtab, _ = header(shstrndx)
    for index in range(shnum):
        name_offset, offset, size = header(index)
        end = elf.index(b"\0", strtab + name_offset)
        if elf[strtab + name_offset : end] == b".modinfo":
            info: dict[str, str] = {}
            for field in elf[offset : offset + size].split(b"\0"):
                key, sep, value = field.decode("utf-8", "replace").partition("=")
                if sep:
                    info.setdefault(key, value)
            return info
    raise VcanGuestError("kernel module has no .modinfo section")


def build_initramfs(out: Path, busybox: Path, modules: list[Module]) -> None:
    """Write an uncompressed ``newc`` cpio: busybox, its applet links, /init, the modules."""
    writer = _CpioWriter()
    for directory in "bin dev proc sys mnt mnt/lower mnt/rw mnt/ovl mnt/root modules".split():
        writer.directory(directory)
    writer.file("bin/busybox", busybox.read_bytes(), 0o755)
    for applet in "sh mount insmod ip chroot mkdir cat echo reboot sync dmesg tail timeout".split():
        writer.symlink(f"bin/{applet}", "busybox")
    writer.file("init", _INIT_TEMPLATE.read_bytes(), 0o755)
    names = []
    for index, module in enumerate(modules):
        file_name = f"{index:02d}-{module.name}.ko"
        writer.file(f"modules/{file_name}", read_module(module.path), 0o644)
        names.append(file_name)
    writer.file("modules/order", ("\n".join(names) + "\n").encode(), 0o644)
    out.write_bytes(writer.finish())


class _CpioWriter:
    """The SVR4 ``newc`` format the kernel unpacks (Documentation/driver-api/early-userspace)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._ino = 1

    def directory(self, name: str) -> None:
        self._entry(name, 0o040755, b"")

    def file(self, name: str, data: bytes, mode: int) -> None:
        self._entry(name, 0o100000 | mode, data)

    def symlink(self, name: str, target: str) -> None:
        self._entry(name, 0o120777, target.encode())

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0, b"", ino=0)
        return b"".join(self._parts)

    def _entry(self, name: str, mode: int, data: bytes, ino: int | None = None) -> None:
        encoded = name.encode() + b"\0"
        if ino is None:
            ino, self._ino = self._ino, self._ino + 1
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(encoded), 0)
        header = b"070701" + b"".join(b"%08X" % value for value in fields)
        self._parts += [header, encoded, _pad(len(header) + len(encoded)), data, _pad(len(data))]


def _pad(length: int) -> bytes:
    return b"\0" * (-length % 4)


def _normalize(name: str) -> str:
    return name.replace("-", "_")


def _find_busybox() -> Path:
    for candidate in _BUSYBOX_CANDIDATES:
        path = Path(candidate)
        if path.is_file() and _is_static(path):
            return path
    raise VcanGuestError(
        "no statically linked busybox (apt-get install busybox-static) for the guest's initramfs"
    )


def _is_static(path: Path) -> bool:
    """No PT_INTERP program header: the ELF64 binary needs no dynamic loader (and no libc)."""
    elf = path.read_bytes()
    if elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        return False
    (phoff,) = struct.unpack_from("<Q", elf, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", elf, 0x36)
    pt_interp = 3
    return all(
        struct.unpack_from("<I", elf, phoff + i * phentsize)[0] != pt_interp for i in range(phnum)
    )


def _download(package: str, into: Path) -> Path:
    if shutil.which("apt-get") is None:
        raise VcanGuestError(f"apt-get not found: cannot download {package}")
    _run(["apt-get", "download", "-q", package], f"download {package}", cwd=into)
    return _single(into.glob(f"{package}_*.deb"), f"{package}_*.deb after apt-get download")


def _prepared(folder: Path, package: str) -> PreparedKernel:
    return PreparedKernel(
        folder=folder,
        vmlinuz=folder / "vmlinuz",
        initramfs=folder / "initramfs.cpio",
        package=package,
    )


def _single(paths: Iterator[Path], what: str) -> Path:
    found = sorted(paths)
    if len(found) != 1:
        raise VcanGuestError(f"expected exactly one {what}, found {[p.name for p in found]}")
    return found[0]


def _run(cmd: list[str], what: str, cwd: Path | None = None) -> str:
    if shutil.which(cmd[0]) is None:
        raise VcanGuestError(f"cannot {what}: {cmd[0]} not found")
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise VcanGuestError(
            f"cannot {what}: {' '.join(cmd)} exited {proc.returncode}\n{proc.stderr.strip()}"
        )
    return proc.stdout


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    with path.open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
