#!/usr/bin/env python3
"""Drive `quadd sim serve` with mjbots' own moteus Python library (and moteus_tool).

    python tests/clients/moteus_client.py /path/to/fdcanusb-pty

Needs `pip install moteus==1.1.1` (CI makes a venv). Exits non-zero on failure.
The pty is not a USB fdcanusb, so the library speaks CRC-checked lines.
"""
import asyncio
import math
import subprocess
import sys

import moteus


async def main(path):
    transport = moteus.Fdcanusb(path)
    # leg 1 lower (id 13), leg 2 upper (id 22): the robot is on the stand
    ids = [13, 22]
    ctl = {i: moteus.Controller(id=i, transport=transport) for i in ids}
    for c in ctl.values():
        await c.set_stop()

    first = {i: await ctl[i].query() for i in ids}
    for i in ids:
        r = first[i]
        assert r.values[moteus.Register.MODE] == 0, f"{i}: stopped after set_stop, got {r}"
        print(f"servo {i}: mode {r.values[moteus.Register.MODE]} position {r.values[moteus.Register.POSITION]:.4f} rev "
              f"voltage {r.values[moteus.Register.VOLTAGE]:.1f} V")

    # move each 0.03 rev from where it is, for 1.5 s of position commands, away
    # from its hard stop: resting, servo 22 (an upper leg) lies within 0.01 rev of
    # its stop at 0.25 rev, where a move up would end
    start = {i: first[i].values[moteus.Register.POSITION] for i in ids}
    away = {13: 1.0, 22: -1.0}
    target = {i: start[i] + 0.03 * away[i] for i in ids}
    result = {}
    for _ in range(300):
        for i in ids:
            result[i] = await ctl[i].set_position(position=target[i], velocity=0.0, maximum_torque=10.0,
                                                  watchdog_timeout=0.5, query=True)
        await asyncio.sleep(0.005)
    for i in ids:
        r = result[i]
        mode = r.values[moteus.Register.MODE]
        pos = r.values[moteus.Register.POSITION]
        print(f"servo {i}: mode {mode} position {pos:.4f} rev (target {target[i]:.4f})")
        assert mode == 10, f"{i}: position mode, got {mode}"
        assert abs(pos - target[i]) < 0.01, f"{i}: reached {pos}, wanted {target[i]}"

    # the diagnostic channel: conf get through the library's stream
    s = moteus.Stream(ctl[13])
    kp = (await s.command(b"conf get servo.pid_position.kp", allow_any_response=True)).decode().strip()
    print(f"servo 13 servo.pid_position.kp = {kp}")
    assert abs(float(kp) - 150.0) < 1e-6, kp

    for c in ctl.values():
        await c.set_stop()
    print("moteus library: ok")


if __name__ == "__main__":
    path = sys.argv[1]
    asyncio.run(main(path))
    # mjbots' own command-line tool
    subprocess.run([sys.executable, "-m", "moteus.moteus_tool", "--fdcanusb", path, "-t", "11", "--stop"], check=True, timeout=30)
    print("moteus_tool: ok")
