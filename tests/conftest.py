"""Shared pytest configuration.

vcan stream: ``tests/vcan_guest/plugin.py`` provides the ``vcan_channel`` fixture and runs
``@pytest.mark.vcan`` tests in a qemu guest where the host kernel has no vcan.
"""

pytest_plugins = ["tests.vcan_guest.plugin"]
