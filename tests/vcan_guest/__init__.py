"""Real SocketCAN tests on a machine whose kernel has no CAN: a throw-away qemu guest.

python-can's ``socketcan`` interface needs a kernel with ``AF_CAN`` and the ``vcan`` driver.
Where the host has them the ``@pytest.mark.vcan`` tests run natively; where it does not (CI
containers, these development machines) this tool boots Debian's stock kernel in qemu (TCG,
no KVM needed), creates ``vcan0`` and ``vcan1`` there, and runs the tests inside the guest
with the host's own interpreter (``sys.executable``, venv included) and working tree.

Usage (from the repository root)::

    pytest                               # vcan tests included: one guest boot for all of them
    pytest -m vcan                       # exactly the vcan tests
    python -m tests.vcan_guest prepare   # fetch the kernel, build the initramfs (cached)
    python -m tests.vcan_guest run -- -m vcan -v tests/drive   # any selection, in the guest
    python -m tests.vcan_guest run --json bench-out/vcan_guest.json -- tests/drive  # + timings

Needs on the host: ``qemu-system-x86_64`` (``apt-get install qemu-system-x86``),
``busybox-static``, and once ``apt-get``/``dpkg-deb`` (a Debian host) to fetch the kernel into
``.cache/vcan-guest/`` (``$AMDRIVE_VCAN_CACHE`` overrides it; about 12 MB once prepared).
Without qemu the vcan tests are skipped with the reason; with ``AMDRIVE_VCAN_REQUIRED=1`` (CI)
they fail instead. pytest options: ``--no-vcan-guest``, ``--vcan-guest-timeout SECONDS``.

How it works
------------
- :mod:`.kernel` downloads ``linux-image-<abi>-amd64`` (what ``linux-image-amd64`` depends
  on), takes ``vmlinuz`` and the modules the guest needs (virtio, 9p, overlay, can, can_raw,
  can_dev, vcan, plus their dependencies read from each module's ``.modinfo``), and writes
  an initramfs: busybox-static, ``init.sh`` as ``/init``, the modules in load order.
- :mod:`.guest` boots ``qemu-system-x86_64 -accel tcg -cpu max`` with the host's ``/`` as a
  read-only 9p share, which ``/init`` mounts under a tmpfs overlay (the guest may write
  anywhere, nothing reaches the host) and chroots into; a per-run folder is the only
  read-write share. The guest's exit status, pytest output, JUnit XML and a JSON-lines stream
  of pytest reports land there. A timeout, ``setpriv --pdeathsig`` and a guest-side
  ``timeout`` make sure no qemu outlives its run.
- :mod:`.plugin` (loaded by ``tests/conftest.py``) gives the ``vcan_channel`` fixture, and on a
  host without vcan replaces each selected vcan test's run by the report the guest produced
  for it, so every host item passes, fails (with the guest's traceback and captured output)
  or skips exactly as in the guest. The guest sees ``AMDRIVE_VCAN_IN_GUEST=1`` and never
  boots a guest itself. With pytest-xdist every worker would boot its own guest.

Timings on the 2-core shared machine this was written on (load average 4-5 from other work):
the guest is ready (vcan up) 6-13 s after qemu starts; ``tests/drive/test_vcan_socketcan.py``
(9 tests) takes 29-45 s per guest run in all. Python imports dominate under emulation, so
hypothesis's pytest plugin (~18 s of imports) is left out of the guest unless a selected
vcan test is a hypothesis test.
"""
