#!/bin/sh
# PID 1 of the vcan guest (busybox sh from the initramfs built by kernel.py).
#
# 1. load the modules listed in /modules/order (dependencies first);
# 2. mount the run folder (9p tag "results", read-write) and the host's root (9p tag
#    "hostroot", read-only) under a tmpfs overlay, so the guest can write anywhere and
#    nothing reaches the host except the run folder;
# 3. create and up vcan0 and vcan1;
# 4. chroot into the host's root and run the run folder's run.sh, output to pytest.out;
# 5. write its exit status to exit_code and power off (qemu runs with -no-reboot).
# Any failure writes guest-error and powers off: the host never waits for a hung guest
# longer than its own timeout.
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

fail() {
    echo "vcan-guest: $*"
    if [ -f /mnt/rw/run.sh ]; then echo "$*" > /mnt/rw/guest-error; fi
    dmesg | tail -n 20
    sync
    reboot -f
}

while read -r module; do
    insmod "/modules/$module" || fail "insmod $module failed"
done < /modules/order

NINEP=trans=virtio,version=9p2000.L,msize=512000
mount -t 9p -o "$NINEP" results /mnt/rw || fail "cannot mount the results share"
mount -t 9p -o "$NINEP,ro,cache=loose" hostroot /mnt/lower || fail "cannot mount the host root"
mount -t tmpfs -o mode=0755 tmpfs /mnt/ovl || fail "cannot mount tmpfs"
mkdir -p /mnt/ovl/upper /mnt/ovl/work
mount -t overlay overlay -o lowerdir=/mnt/lower,upperdir=/mnt/ovl/upper,workdir=/mnt/ovl/work \
    /mnt/root || fail "cannot mount the overlay root"

# RESULTS_DIR: the run folder's path on the host, bind-mounted at the same path in the guest;
# TIMEOUT_S: the guest's own limit for run.sh (then it powers off, host or no host).
. /mnt/rw/guest.env
mount -t proc proc /mnt/root/proc
mount -t sysfs sysfs /mnt/root/sys
mount -t devtmpfs devtmpfs /mnt/root/dev
mount -t tmpfs tmpfs /mnt/root/run
mkdir -p "/mnt/root$RESULTS_DIR"
mount -o bind /mnt/rw "/mnt/root$RESULTS_DIR" || fail "cannot bind the run folder"

ip link set lo up
for channel in vcan0 vcan1; do
    ip link add dev "$channel" type vcan || fail "ip link add $channel type vcan failed"
    ip link set "$channel" up || fail "ip link set $channel up failed"
done
cat /proc/uptime > /mnt/rw/ready

timeout -s KILL "$TIMEOUT_S" chroot /mnt/root /bin/sh "$RESULTS_DIR/run.sh" \
    > /mnt/rw/pytest.out 2>&1
status=$?
if [ "$status" = 137 ]; then fail "run.sh killed after its ${TIMEOUT_S} s limit"; fi
echo "$status" > /mnt/rw/exit_code
sync
reboot -f
