"""The vcan guest tool itself: initramfs format, module dependencies, and the pytest plugin.

The plugin test runs a real pytest session in a subprocess with passing, failing and skipping
vcan tests and checks each outcome arrives at the host as the guest saw it (natively where the
kernel has vcan): a guest that swallowed failures would fail it.
"""

from __future__ import annotations

import lzma
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests.vcan_guest.errors import VcanGuestError
from tests.vcan_guest.guest import run_pytest
from tests.vcan_guest.kernel import (
    ROOT_MODULES,
    Module,
    _CpioWriter,
    _is_static,
    find_prepared,
    modinfo,
    resolve_modules,
)
from tests.vcan_guest.plugin import REQUIRED_ENV, native_vcan_reason

REPO = Path(__file__).resolve().parents[1]


def _fake_module(name: str, depends: str, extra: bytes = b"") -> bytes:
    """A minimal ELF64 relocatable with a .modinfo section, as the kernel's modpost writes."""
    modinfo_bytes = b"license=GPL\0" + extra + f"depends={depends}\0name={name}\0".encode()
    shstrtab = b"\0.modinfo\0.shstrtab\0"
    modinfo_off = 64
    shstr_off = modinfo_off + len(modinfo_bytes)
    shoff = (shstr_off + len(shstrtab) + 7) // 8 * 8
    header = struct.pack(
        "<16sHHIQQQIHHHHHH",
        b"\x7fELF\x02\x01\x01" + b"\0" * 9, 1, 62, 1, 0, 0, shoff, 0, 64, 0, 0, 64, 3, 2,
    )  # fmt: skip
    sections = b"\0" * 64
    sections += struct.pack("<IIQQQQIIQQ", 1, 1, 0, 0, modinfo_off, len(modinfo_bytes), 0, 0, 1, 0)
    sections += struct.pack("<IIQQQQIIQQ", 10, 3, 0, 0, shstr_off, len(shstrtab), 0, 0, 1, 0)
    body = header + modinfo_bytes + shstrtab
    return body + b"\0" * (shoff - len(body)) + sections


def _tree(tmp_path: Path, modules: dict[str, str], builtin: tuple[str, ...] = ()) -> Path:
    moddir = tmp_path / "lib/modules/6.1.0-test"
    for file_name, depends in modules.items():
        path = moddir / "kernel" / file_name
        path.parent.mkdir(parents=True, exist_ok=True)
        name = path.name.split(".ko")[0].replace("-", "_")
        data = _fake_module(name, depends)
        path.write_bytes(lzma.compress(data) if file_name.endswith(".xz") else data)
    (moddir / "modules.builtin").write_text("".join(f"kernel/{b}\n" for b in builtin))
    return moddir


def test_modinfo_reads_key_value_pairs() -> None:
    info = modinfo(_fake_module("vcan", "can-dev", extra=b"alias=rtnl-link-vcan\0"))
    assert info == {
        "license": "GPL",
        "alias": "rtnl-link-vcan",
        "depends": "can-dev",
        "name": "vcan",
    }


def test_modinfo_rejects_what_is_not_a_module() -> None:
    with pytest.raises(VcanGuestError, match="ELF64"):
        modinfo(b"#!/bin/sh\n")
    without = _fake_module("x", "").replace(b".modinfo", b".notinfo")
    with pytest.raises(VcanGuestError, match=r"no \.modinfo"):
        modinfo(without)


def test_resolve_modules_orders_dependencies_first_and_decompresses(tmp_path: Path) -> None:
    moddir = _tree(
        tmp_path,
        {
            "drivers/net/can/vcan.ko.xz": "can-dev",
            "drivers/net/can/dev/can-dev.ko": "",
            "net/can/can-raw.ko": "can",
            "net/can/can.ko": "",
            "net/can/can-gw.ko": "can",  # not needed: left out
        },
    )
    order = resolve_modules(moddir, ("can_raw", "vcan"))
    assert [m.name for m in order] == ["can", "can_raw", "can_dev", "vcan"]
    assert order[3] == Module(
        name="vcan", path=moddir / "kernel/drivers/net/can/vcan.ko.xz", depends=("can-dev",)
    )


def test_resolve_modules_skips_built_in_and_names_what_is_missing(tmp_path: Path) -> None:
    moddir = _tree(
        tmp_path, {"net/can/can-raw.ko": "can", "drivers/net/can/vcan.ko": "can-dev"},
        builtin=("net/can/can.ko",),
    )  # fmt: skip
    assert [m.name for m in resolve_modules(moddir, ("can_raw",))] == ["can_raw"]
    with pytest.raises(VcanGuestError, match=r"'can_dev' \(needed by vcan\)"):
        resolve_modules(moddir, ("vcan",))


def test_resolve_modules_reports_a_cycle(tmp_path: Path) -> None:
    moddir = _tree(tmp_path, {"a.ko": "b", "b.ko": "a"})
    with pytest.raises(VcanGuestError, match="cycle: a -> b -> a"):
        resolve_modules(moddir, ("a",))


@pytest.mark.skipif(shutil.which("busybox") is None, reason="busybox not installed")
def test_cpio_archive_unpacks_with_busybox(tmp_path: Path) -> None:
    writer = _CpioWriter()
    writer.directory("bin")
    writer.file("bin/tool", b"#!/bin/sh\necho hi\n", 0o755)
    writer.symlink("bin/alias", "tool")
    writer.file("odd-length", b"abc", 0o644)  # exercises the 4-byte padding
    archive = tmp_path / "a.cpio"
    archive.write_bytes(writer.finish())
    out = tmp_path / "out"
    out.mkdir()
    with archive.open("rb") as stdin:
        subprocess.run(["busybox", "cpio", "-i", "-d"], stdin=stdin, cwd=out, check=True)
    assert (out / "bin/tool").read_bytes() == b"#!/bin/sh\necho hi\n"
    assert (out / "bin/tool").stat().st_mode & 0o777 == 0o755
    assert os.readlink(out / "bin/alias") == "tool"
    assert (out / "odd-length").read_bytes() == b"abc"


def _needs_guest() -> None:
    missing = []
    if shutil.which("qemu-system-x86_64") is None:
        missing.append("qemu-system-x86_64")
    if find_prepared() is None:
        missing.append("a prepared kernel (python -m tests.vcan_guest prepare)")
    if missing:
        reason = f"no guest: missing {', '.join(missing)}"
        if os.environ.get(REQUIRED_ENV) == "1":
            pytest.fail(reason)
        pytest.skip(reason)


def test_static_check_tells_busybox_static_from_a_dynamic_binary() -> None:
    assert not _is_static(Path(sys.executable).resolve())  # CPython is dynamically linked
    if shutil.which("dpkg-query") is None:
        return
    installed = subprocess.run(
        ["dpkg-query", "-W", "-f=${Status}", "busybox-static"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    if installed.stdout.endswith("installed"):
        assert _is_static(Path("/bin/busybox"))


def _processes_mentioning(text: str) -> list[str]:
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # exited meanwhile
            continue
        if text in argv:
            found.append(argv)
    return found


def test_guest_timeout_raises_and_leaves_no_qemu(tmp_path: Path) -> None:
    _needs_guest()
    with pytest.raises(VcanGuestError, match="timed out after 2 s"):
        run_pytest(["--co"], kernel=find_prepared(), timeout_s=2, runs_dir=tmp_path)
    assert _processes_mentioning(str(tmp_path)) == []


def test_prepared_initramfs_loads_every_module_after_its_dependencies(tmp_path: Path) -> None:
    kernel = find_prepared()
    if kernel is None or shutil.which("busybox") is None:
        if os.environ.get(REQUIRED_ENV) == "1":
            pytest.fail("no prepared kernel or no busybox")
        pytest.skip("no prepared kernel (python -m tests.vcan_guest prepare) or no busybox")
    with kernel.initramfs.open("rb") as stdin:
        subprocess.run(["busybox", "cpio", "-i", "-d"], stdin=stdin, cwd=tmp_path, check=True)
    order = (tmp_path / "modules/order").read_text().split()
    loaded: set[str] = set()
    for file_name in order:
        info = modinfo((tmp_path / "modules" / file_name).read_bytes())
        depends = {d.replace("-", "_") for d in info["depends"].split(",") if d}
        assert depends <= loaded, f"{file_name} loads before {depends - loaded}"
        loaded.add(info["name"])
    assert set(ROOT_MODULES) <= loaded
    assert os.access(tmp_path / "init", os.X_OK)


@pytest.mark.slow
def test_guest_outcomes_reach_the_host_item_by_item(tmp_path: Path) -> None:
    if native_vcan_reason() is not None:
        _needs_guest()
    (tmp_path / "conftest.py").write_text('pytest_plugins = ["tests.vcan_guest.plugin"]\n')
    # Host tests before and after the guest's ones, in other folders: the host must tear down
    # what the earlier host test set up although the guest items never ran here.
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
    (tmp_path / "a/test_a.py").write_text("def test_host_before():\n    pass\n")
    (tmp_path / "b/test_b.py").write_text("def test_host_after():\n    pass\n")
    (tmp_path / "a/test_probe.py").write_text(
        textwrap.dedent(
            """
            import socket

            import can
            import pytest


            @pytest.mark.vcan
            def test_passes(vcan_channel):
                bus = can.Bus(interface="socketcan", channel=vcan_channel)
                bus.shutdown()
                socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()


            @pytest.mark.vcan
            def test_fails(vcan_channel):
                print("printed in the test")
                assert vcan_channel == "can7", "failure text 0x7b"


            @pytest.mark.vcan
            def test_skips(vcan_channel):
                pytest.skip("skip reason 0x7c")


            def test_host_only():
                pass
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop(REQUIRED_ENV, None)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA",
         f"--junitxml={tmp_path / 'host.xml'}", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    outcomes = {}
    for case in ET.parse(tmp_path / "host.xml").getroot().iter("testcase"):
        children = [child.tag for child in case if child.tag in ("failure", "skipped", "error")]
        outcomes[case.get("name")] = (children or ["passed"])[0]
    assert outcomes == {
        "test_passes": "passed",
        "test_fails": "failure",
        "test_skips": "skipped",
        "test_host_only": "passed",
        "test_host_before": "passed",
        "test_host_after": "passed",
    }
    assert "failure text 0x7b" in proc.stdout
    assert "printed in the test" in proc.stdout
    assert "skip reason 0x7c" in proc.stdout
    if native_vcan_reason() is not None:
        assert proc.stdout.count("vcan guest: booting qemu for 3 vcan test(s)") == 1
