"""Scenario generators shared by the benchmarks (TOML text, parsed by cpf.scenario)."""

from __future__ import annotations

#: The integration step of :func:`line_fleet_toml` (s).
LINE_DT = 0.05


def line_fleet_toml(
    n: int,
    *,
    duration: float = 300.0,
    dt: float = LINE_DT,
    h: float = 10.0,
    telemetry_period: float = 1.0,
    topology: str = "ring",
    fleet: str = "bench",
    mode: str = "lockstep",
) -> str:
    """n paper vessels on parallel straight lines y = 20 k, a ring, h = 10 s, v_L = 1.

    Vehicles start 1-3 m off their path with spread-out gamma(t0), so both the path
    followers and the coordination have work to do throughout the run.
    """
    lines = [
        "schema = 1",
        f'fleet = "{fleet}"',
        "seed = 1",
        "[time]",
        f"duration = {duration}",
        f"dt = {dt}",
        f"h = {h}",
        f"telemetry_period = {telemetry_period}",
        f'mode = "{mode}"',
        "[coordination]",
        "v_L = 1.0",
        'gains = "auto"',
        "[controller]",
        "K1 = [0.15, 0.15, 0.15]",
        "K2 = [200.0, 200.0, 200.0]",
        "[topology]",
        f'family = "{topology}"',
        "[formation]",
        f"initial = [{', '.join('0.0' for _ in range(n))}]",
    ]
    for k in range(1, n + 1):
        y = 20.0 * k
        lines += [
            f"[paths.p{k}]",
            "gamma_start = -1000.0",
            f'segments = [{{ type = "line", start = [-1000.0, {y}], heading_deg = 0.0, '
            f"length = 4000.0 }}]",
        ]
    for k in range(1, n + 1):
        lines += [
            "[[vehicles]]",
            f"id = {k}",
            'preset = "paper-vessel"',
            f'path = "p{k}"',
            f"position = [{-3.0 * (k % 5)}, {20.0 * k + 1.0 + (k % 3)}]",
            f"heading_deg = {10.0 * (k % 7) - 30.0}",
        ]
    return "\n".join(lines) + "\n"
