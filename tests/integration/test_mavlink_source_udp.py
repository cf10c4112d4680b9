"""``safefollow service localisation --source mavlink`` as a real process: real MAVLink 2
packets from pymavlink over UDP on loopback in, PoseEstimates on real zenoh out; garbage and
NaN-laden packets are counted in its status and never published; SIGTERM stops it in < 1 s."""

from __future__ import annotations

import itertools
import math
import os
import socket
import time
from pathlib import Path

import pymap3d
import pytest
import zenoh

from schemas import Keys, PoseEstimate, ServiceState, ServiceStatus, decode
from services.mavlink_common import mavlink2, mavutil
from tests.support import Collector, ServiceProcess, free_port, wait_for

KEYS = Keys()
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0
NAN = float("nan")
ICAO = 0xABCDEF
ADSB_FLAGS = (
    mavlink2.ADSB_FLAGS_VALID_COORDS
    | mavlink2.ADSB_FLAGS_VALID_ALTITUDE
    | mavlink2.ADSB_FLAGS_VALID_HEADING
    | mavlink2.ADSB_FLAGS_VALID_VELOCITY
    | mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
)


def _start(tmp_path: Path, endpoint: str, port: int) -> ServiceProcess:
    return ServiceProcess(
        [
            "service",
            "localisation",
            "--source",
            "mavlink",
            "--listen-mavlink",
            f"udpin:127.0.0.1:{port}",
            "--origin",
            f"{LAT0},{LON0},{ALT0}",
            "--map",
            "2=target",
            "--map-icao",
            f"{ICAO:06X}=target",
            "--local-frame",
            "target=10,20,-1",
            "--connect",
            endpoint,
            "--instance",
            "mav-it",
        ],
        tmp_path / "localisation-mavlink.log",
        env={"SAFEFOLLOW__NO_DATA_DEGRADED_S": "1.0"},  # status DEGRADED 1 s after the feed stops
    )


def _subscribe(session: zenoh.Session) -> tuple[Collector, Collector, list[object]]:
    poses, statuses = Collector(), Collector()
    subs = [
        session.declare_subscriber(
            KEYS.pose("target", "mavlink"),
            lambda s: poses.add(
                (decode(s.payload.to_bytes(), PoseEstimate, encoding=str(s.encoding)), time.time())
            ),
        ),
        session.declare_subscriber(
            KEYS.status("system", "localisation-mavlink"),
            lambda s: statuses.add(decode(s.payload.to_bytes(), ServiceStatus)),
        ),
    ]
    return poses, statuses, subs


def _latest_counters(statuses: Collector) -> dict[str, int]:
    snap = statuses.snapshot()
    return snap[-1].counters if snap else {}


def test_mavlink_positions_arrive_on_zenoh_and_bad_packets_are_counted(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    poses, statuses, subs = _subscribe(zsession)
    with _start(tmp_path, zenoh_endpoint, port) as proc:
        wait_for(
            lambda: any(s.state is ServiceState.OK for s in statuses.snapshot()),
            20,
            "an OK status from localisation-mavlink",
        )
        target = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=2, source_component=1
        )
        adsb_rx = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=51, source_component=156
        )
        stranger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        boot_epoch = time.time() - 123.0  # the target "booted" 123 s ago on its own clock
        sent: list[tuple[float, float]] = []  # (true Unix time of the fix, north m)

        def send_gpi(north_m: float) -> None:
            now = time.time()
            lat = LAT0 + north_m / 111_200.0
            target.mav.global_position_int_send(
                int((now - boot_epoch) * 1e3),
                round(lat * 1e7),
                round(LON0 * 1e7),
                round((ALT0 + 15.0) * 1e3),
                15_000,
                200,
                -100,
                -50,
                65535,
            )
            sent.append((now, north_m))

        try:
            # 1. GLOBAL_POSITION_INT at 10 Hz, flying north at 2 m/s
            for i in range(10):
                send_gpi(0.2 * i)
                time.sleep(0.1)
            wait_for(lambda: len(poses.snapshot()) >= 10, 10, "10 GPS poses")
            gps = [p for p, _ in poses.snapshot()]
            for est, (t_true, north_m) in zip(gps, sent, strict=True):
                lat_q = round((LAT0 + north_m / 111_200.0) * 1e7) * 1e-7
                expected = pymap3d.geodetic2ned(
                    lat_q, round(LON0 * 1e7) * 1e-7, ALT0 + 15.0, LAT0, LON0, ALT0
                )
                assert est.position_ned_m == pytest.approx(expected, abs=1e-3)
                assert est.velocity_ned_mps == pytest.approx((2.0, -1.0, -0.5), abs=1e-3)
                assert est.covariance_ned_m2 == pytest.approx((2.25, 0, 0, 0, 2.25, 0, 0, 0, 9.0))
                # stamp: when the fix was true, recovered from the sender's boot clock
                assert abs(est.stamp - t_true) < 0.05, (est.stamp, t_true)
                assert est.sent_at is not None and est.stamp <= est.sent_at
            assert [p.seq for p in gps] == list(range(1, 11))
            spacing = [b.stamp - a.stamp for a, b in itertools.pairwise(gps)]
            assert all(0.05 < dt < 0.2 for dt in spacing), spacing

            # 2. ODOMETRY in the target's LOCAL_NED frame, which sits at (10, 20, -1) in ours
            cov = [NAN] * 21
            cov[0], cov[6], cov[11] = 0.04, 0.09, 0.16
            cov[1:6] = [0.0] * 5
            cov[7:11] = [0.0] * 4
            target.mav.odometry_send(
                int((time.time() - boot_epoch) * 1e6),
                mavlink2.MAV_FRAME_LOCAL_NED,
                mavlink2.MAV_FRAME_LOCAL_NED,
                1.0,
                2.0,
                -3.0,
                [1.0, 0.0, 0.0, 0.0],
                0.5,
                0.25,
                0.0,
                0.0,
                0.0,
                0.0,
                cov,
                [NAN] * 21,
                0,
                mavlink2.MAV_ESTIMATOR_TYPE_VIO,
                90,
            )
            wait_for(lambda: len(poses.snapshot()) >= 11, 5, "the ODOMETRY pose")
            od = poses.snapshot()[10][0]
            assert od.position_ned_m == pytest.approx((11.0, 22.0, -4.0), abs=1e-5)
            assert od.velocity_ned_mps == pytest.approx((0.5, 0.25, 0.0), abs=1e-6)
            assert od.covariance_ned_m2 == pytest.approx(
                (0.04, 0, 0, 0, 0.09, 0, 0, 0, 0.16), abs=1e-7
            )

            # 3. ADSB_VEHICLE relayed by an ADS-B receiver (another sysid), mapped by ICAO
            t_adsb = time.time()
            adsb_rx.mav.adsb_vehicle_send(
                ICAO,
                round((LAT0 + 0.000899) * 1e7),
                round(LON0 * 1e7),
                mavlink2.ADSB_ALTITUDE_TYPE_GEOMETRIC,
                round((ALT0 + 20.0) * 1e3),
                9000,
                1000,
                200,
                b"TARGET",
                mavlink2.ADSB_EMITTER_TYPE_UAV,
                0,
                ADSB_FLAGS,
                0,
            )
            wait_for(lambda: len(poses.snapshot()) >= 12, 5, "the ADSB pose")
            ad = poses.snapshot()[11][0]
            assert ad.position_ned_m[0] == pytest.approx(100.0, abs=0.2)
            assert ad.position_ned_m[2] == pytest.approx(-20.0, abs=0.01)
            assert ad.velocity_ned_mps == pytest.approx((0.0, 10.0, -2.0), abs=1e-3)
            assert ad.stamp == pytest.approx(t_adsb - 0.1, abs=0.05)  # receive - latency

            # 4. garbage, truncated and corrupt datagrams, NaN and sentinel messages
            n_before = len(poses.snapshot())
            raw.sendto(b"definitely not mavlink", ("127.0.0.1", port))
            raw.sendto(
                os.urandom(64).replace(b"\xfd", b"\x01").replace(b"\xfe", b"\x01"),
                ("127.0.0.1", port),
            )
            raw.sendto(bytes([0xFD, 200, 0, 0, 0, 2, 1, 0, 0, 0]), ("127.0.0.1", port))
            tx = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
            good = mavlink2.MAVLink_global_position_int_message(
                int((time.time() - boot_epoch) * 1e3),
                round(LAT0 * 1e7),
                round(LON0 * 1e7),
                round(ALT0 * 1e3),
                0,
                0,
                0,
                0,
                65535,
            ).pack(tx)
            corrupt = bytearray(good)
            corrupt[-1] ^= 0x5A
            raw.sendto(bytes(corrupt), ("127.0.0.1", port))
            raw.sendto(good[:15], ("127.0.0.1", port))
            target.mav.odometry_send(
                int((time.time() - boot_epoch) * 1e6),
                mavlink2.MAV_FRAME_LOCAL_NED,
                mavlink2.MAV_FRAME_LOCAL_NED,
                NAN,
                NAN,
                NAN,
                [NAN] * 4,
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                [NAN] * 21,
                [NAN] * 21,
                0,
                0,
                0,
            )
            target.mav.global_position_int_send(
                int((time.time() - boot_epoch) * 1e3),
                2**31 - 1,
                2**31 - 1,
                2**31 - 1,
                0,
                0,
                0,
                0,
                65535,
            )
            stranger.mav.global_position_int_send(
                int((time.time() - boot_epoch) * 1e3),
                round(LAT0 * 1e7),
                round(LON0 * 1e7),
                round(ALT0 * 1e3),
                0,
                0,
                0,
                0,
                65535,
            )
            time.sleep(0.05)
            # then a good fix right behind them: it is published, nothing else was
            send_gpi(2.2)
            wait_for(lambda: len(poses.snapshot()) >= n_before + 1, 5, "the fix after garbage")
            time.sleep(0.3)
            after = [p for p, _ in poses.snapshot()[n_before:]]
            assert len(after) == 1, after
            assert after[0].position_ned_m[0] == pytest.approx(2.2, abs=0.02)
            assert all(math.isfinite(v) for p, _ in poses.snapshot() for v in p.position_ned_m)

            def counted() -> dict[str, int] | None:
                c = _latest_counters(statuses)
                need = (
                    "rejected.not_finite",
                    "rejected.unknown_sentinel",
                    "rejected.unmapped_sysid",
                    "rx.bad_data",
                    "rx.truncated",
                )
                return c if all(c.get(k, 0) >= 1 for k in need) else None

            counters = wait_for(counted, 5, "rejection counters in the status")
            assert counters["published.target"] == n_before + 1
            assert counters["accepted.GLOBAL_POSITION_INT"] == 11
            assert counters["rejected.total"] == 3
            assert proc.proc.poll() is None, proc.log_text()
            assert "rejected ODOMETRY from 2/1: not_finite" in proc.log_text()

            # 5. the feed stops: the status says so
            def degraded() -> bool:
                snap = statuses.snapshot()
                return bool(snap) and snap[-1].state is ServiceState.DEGRADED

            wait_for(degraded, 5, "DEGRADED once no position arrives")
            assert "no position published" in statuses.snapshot()[-1].detail
        finally:
            target.close()
            adsb_rx.close()
            stranger.close()
            raw.close()

        rc, took_s = proc.terminate(timeout_s=5)
        assert rc == 0, proc.log_text()
        assert took_s < 1.0, f"SIGTERM took {took_s:.2f} s"
        assert "Traceback" not in proc.log_text()
    for sub in subs:
        sub.undeclare()


def test_the_module_runs_on_its_own_and_rejects_a_bad_command_line(tmp_path: Path) -> None:
    with ServiceProcess(
        ["--map", "2=target"], tmp_path / "bad.log", module="services.localisation.mavlink.cli"
    ) as proc:
        assert proc.proc.wait(20) == 2
        assert "--origin" in proc.log_text()
