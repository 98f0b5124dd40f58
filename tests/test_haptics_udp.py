"""The udp device: the documented packet format, and a round trip with the bridge on 127.0.0.1."""

import socket
import time

import numpy as np
import pytest

from warp_rheo.haptics import udp
from warp_rheo.haptics.bridge import Bridge, BridgeConfig, Workspace
from warp_rheo.haptics.devices import DeviceError, UdpDevice
from warp_rheo.haptics.safety import SafetyConfig


def test_packets_have_the_documented_layout_and_round_trip():
    assert udp.POSE.size == 68 and udp.FORCE.size == 56
    pkt = udp.pack_pose(7, 123456, (0.01, -0.02, 0.03), (0.0, 1.0, 0.0, 0.0), (0.1, 0.2, 0.3), buttons=5)
    assert pkt[:4] == b"WRHP" and int.from_bytes(pkt[4:6], "little") == 1
    assert int.from_bytes(pkt[8:12], "little") == 7
    assert np.frombuffer(pkt[20:32], "<f4").tolist() == pytest.approx([0.01, -0.02, 0.03])
    seq, t_us, pos, q, v, buttons, flags = udp.unpack_pose(pkt)
    assert (seq, t_us, buttons) == (7, 123456, 5)
    assert pos == pytest.approx((0.01, -0.02, 0.03)) and q == pytest.approx((0.0, 1.0, 0.0, 0.0))
    assert v == pytest.approx((0.1, 0.2, 0.3)) and flags & udp.POSE_ORIENTATION and flags & udp.POSE_VELOCITY
    f = udp.pack_force(9, 7, 42, (1.0, -2.0, 3.0), age_us=1500, flags=4)
    assert f[:4] == b"WRHF"
    assert udp.unpack_force(f) == (9, 7, 42, pytest.approx((1.0, -2.0, 3.0)), (0.0, 0.0, 0.0), 1500, 4)


@pytest.mark.parametrize("junk", [b"", b"WRHP", b"XXXX" + bytes(64), udp.pack_pose(1, 0, (float("nan"), 0, 0))])
def test_malformed_pose_datagrams_are_rejected(junk):
    assert udp.unpack_pose(junk) is None


def test_udp_device_binds_localhost_only():
    with pytest.raises(DeviceError, match="localhost"):
        UdpDevice(host="0.0.0.0")


def test_udp_device_round_trips_with_the_bridge_on_localhost():
    k = 2000.0
    cfg = BridgeConfig(device={"backend": "udp", "host": "127.0.0.1", "port": 0},
                       workspace=Workspace(origin=(0.0, 0.0, 0.0), scale=1.0), coupling_stiffness=k,
                       coupling_damping=0.0, safety=SafetyConfig(max_force=9.0, max_force_rate=1e9),
                       cpu=None, rt_priority=None, nice=0, lock_memory=False, trace_capacity=20_000)
    dev_pos = (0.001, -0.002, 0.0005)  # [m]: F_vc = k (x_dev - x_proxy), device gets -F_vc
    with Bridge(cfg) as bridge:
        port = bridge.start()["device"]["port"]
        assert port > 0
        bridge.begin()
        with udp.UdpDriver(port) as drv:
            assert drv.sock.getsockname()[0] == "127.0.0.1"
            got = None
            end = time.perf_counter() + 10.0
            step = 0
            while time.perf_counter() < end:
                step += 1  # a live solver's step advances
                bridge.block["proxy"].write(step, time.perf_counter_ns(), 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
                drv.send_pose(dev_pos, (0.9238795, 0.3826834, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))
                got = drv.poll()
                if got is not None and got[1] >= 20 and got[6] == 0:  # acked a recent pose, force fully on
                    break
                time.sleep(0.001)
            # a garbage datagram is counted and ignored
            drv.sock.sendto(b"hello", ("127.0.0.1", port))
            time.sleep(0.02)
            drv.goodbye()
            time.sleep(0.02)
        _, pose = bridge.block["pose"].read()
        report = bridge.stop()
    assert got is not None, "no force datagram came back"
    seq, ack, t_us, force, torque, age_us, flags = got
    expect = [-k * c for c in dev_pos]
    assert force == pytest.approx(expect, rel=1e-5, abs=1e-5)
    assert torque == (0.0, 0.0, 0.0) and age_us < 20_000
    assert 0 < ack <= drv.seq
    rows = bridge.trace_rows
    from warp_rheo.haptics.bridge import TRACE_COLUMNS as COLS

    oriented = rows[rows[:, COLS.index("dev_qx")] != 0]
    assert len(oriented) > 0, "the 6-DOF orientation is recorded in the trace"
    assert oriented[-1, COLS.index("dev_qw")] == pytest.approx(0.9238795, abs=1e-6)
    assert report["device"]["rejected"] >= 1 and report["device"]["received"] >= 20
    assert pose is not None


def test_only_loopback_is_used():
    """The driver and the device refuse anything but 127.0.0.1 (no traffic leaves the machine)."""
    d = udp.UdpDriver(port=9)
    try:
        assert d.addr[0] == "127.0.0.1"
        assert d.sock.family == socket.AF_INET and d.sock.getsockname()[0] == "127.0.0.1"
    finally:
        d.close()
