"""Real SocketCAN tests on a machine whose kernel has no CAN: a throw-away qemu guest.

python-can's ``socketcan`` interface needs a kernel with ``AF_CAN`` and the ``vcan`` driver.
Where the host has them the ``@pytest.mark.vcan`` tests run natively; where it does not (CI
containers, these development machines) this tool boots Debian's stock kernel in qemu (TCG,
no KVM needed), creates ``vcan0`` and ``vcan1`` there, and runs the tests inside the guest
with the host's own interpreter and working tree, shared read-only over 9p.

Usage (from the repository root)::

    pytest                               # vcan tests included: one guest boot for all of them
    pytest -m vcan                       # exactly the vcan tests
    python -m tests.vcan_guest prepare   # fetch the kernel, build the initramfs (cached)
    python -m tests.vcan_guest run -- tests/drive -m vcan -v   # any pytest selection, in the guest

Needs on the host: ``qemu-system-x86_64`` (``apt-get install qemu-system-x86``),
``busybox-static``, and once ``apt-get``/``dpkg-deb`` to fetch the kernel into
``.cache/vcan-guest/`` (``$AMDRIVE_VCAN_CACHE`` overrides it). Without qemu the vcan tests are
skipped with the reason; with ``AMDRIVE_VCAN_REQUIRED=1`` (CI) they fail instead.

Modules: :mod:`.kernel` prepares the cache, :mod:`.guest` boots and runs one selection,
:mod:`.plugin` is the pytest side (the ``vcan_channel`` fixture, native or guest backend).
"""
