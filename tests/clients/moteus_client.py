#!/usr/bin/env python3
"""Drive `quadd sim serve` with mjbots' own moteus Python library (and moteus_tool).

    python tests/clients/moteus_client.py /path/to/fdcanusb-pty

Needs `pip install moteus==1.1.1` (CI makes a venv). Exits non-zero on failure.
The pty is not a USB fdcanusb, so the library speaks CRC-checked lines.
"""
import asyncio
import json
import math
import subprocess
import sys
import tempfile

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

    # current mode (9) from the library: its q current is the torque (0.09 N m/A x 19 at the output)
    r = await ctl[13].set_current(q_A=0.5, d_A=0.0, query=True)
    await asyncio.sleep(0.02)
    r = await ctl[13].set_current(q_A=0.5, d_A=0.0, query=True)
    mode, torque = r.values[moteus.Register.MODE], r.values[moteus.Register.TORQUE]
    print(f"servo 13 in current mode: mode {mode} torque {torque:.3f} N m")
    assert mode == 9 and abs(torque - 0.5 * 0.09 * 19) < 0.02, r
    await ctl[13].set_stop()

    # the diagnostic channel: conf get through the library's stream
    s = moteus.Stream(ctl[13])
    kp = (await s.command(b"conf get servo.pid_position.kp", allow_any_response=True)).decode().strip()
    print(f"servo 13 servo.pid_position.kp = {kp}")
    assert abs(float(kp) - 150.0) < 1e-6, kp

    # set output nearest (register 0x130): the reading nearest 0 that the encoder allows
    await ctl[13].set_output_nearest(position=0.0)
    r = await ctl[13].query()
    pos = r.values[moteus.Register.POSITION]
    print(f"servo 13 after set_output_nearest(0): {pos:.4f} rev")
    assert abs(pos) <= 1.0 / 38.0 + 1e-3, pos
    # set output exact (register 0x131)
    await ctl[13].set_output_exact(position=0.125)
    r = await ctl[13].query()
    assert abs(r.values[moteus.Register.POSITION] - 0.125) < 1e-3, r

    # a broadcast stop (id 0x7f) stops every servo on the bus
    for i in ids:
        await ctl[i].set_position(position=math.nan, velocity=0.0, watchdog_timeout=2.0, query=False)
    await asyncio.sleep(0.05)
    for i in ids:
        assert (await ctl[i].query()).values[moteus.Register.MODE] == 10
    await moteus.Controller(id=0x7f, transport=transport).set_stop(query=False)
    # (a command acts from the servo's next control step)
    await asyncio.sleep(0.05)
    for i in ids:
        mode = (await ctl[i].query()).values[moteus.Register.MODE]
        assert mode == 0, f"{i}: stopped by the broadcast, got mode {mode}"
    print("broadcast stop: ok")
    print("moteus library: ok")


def tool(path, *args):
    """moteus_tool on servo 11; its output."""
    r = subprocess.run([sys.executable, "-m", "moteus.moteus_tool", "--fdcanusb", path, "-t", "11", *args],
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise SystemExit(f"moteus_tool {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r.stdout


if __name__ == "__main__":
    path = sys.argv[1]
    asyncio.run(main(path))
    # mjbots' own command-line tool
    tool(path, "--stop")
    info = json.loads(tool(path, "--info"))
    print(f"moteus_tool --info: {info}")
    assert info["git_hash"].startswith("717561642d73696d"), info  # "quad-sim" in hex
    dump = tool(path, "--dump-config")
    assert "servo.pid_position.kp 150.000000" in dump and "id.id 11" in dump, dump
    with tempfile.NamedTemporaryFile("w", suffix=".cfg", delete=False) as f:
        f.write(dump.replace("servo.pid_position.kd 10.000000", "servo.pid_position.kd 9.500000"))
    tool(path, "--restore-config", f.name)
    assert "servo.pid_position.kd 9.500000" in tool(path, "--dump-config"), "restored"
    tool(path, "--zero-offset")
    after = tool(path, "--dump-config")
    offset = [l for l in after.splitlines() if l.startswith("motor_position.output.offset ")]
    assert offset and abs(float(offset[0].split()[1])) <= 1.0 / 38.0 + 1e-6, offset
    print("moteus_tool: ok")
