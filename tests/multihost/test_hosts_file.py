"""The hosts file (validation, placement) and the per-host bundles' credentials (issue 11).
No network namespace needed: these run everywhere."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT

from cpf.deploy.bundle import ROUTER_FILE, bundle_secrets, read_host_part, render_bundles
from cpf.deploy.hosts import load_hosts, parse_hosts
from cpf.errors import ScenarioError

THREE = ROOT / "deploy" / "lab" / "three-hosts.toml"


def _hosts(**top: Any) -> dict[str, Any]:
    raw: dict[str, Any] = {
        "shim": "a",
        "host": [{"name": "a", "address": "10.0.0.1"},
                 {"name": "b", "address": "10.0.0.2", "vehicles": "spread"},
                 {"name": "c", "address": "10.0.0.3", "vehicles": "spread"}],
    }
    raw.update(top)
    return raw


def test_shipped_lab_spreads_the_vehicles_over_the_other_two_hosts() -> None:
    h = load_hosts(THREE)
    assert (h.shim, h.logger, h.names) == ("h1", "h1", ("h1", "h2", "h3"))
    # round-robin in id order over the spreading hosts
    assert h.placement([1, 2, 3]) == {"h1": (), "h2": (1, 3), "h3": (2,)}
    assert h.program_hosts([1, 2, 3])["vehicle-2"] == "h3"
    assert h.router_endpoint("h1") == "tcp/10.77.3.1:7447"


def test_explicit_placement_wins_and_the_rest_is_spread() -> None:
    raw = _hosts()
    raw["host"][2]["vehicles"] = [4, 1]
    h = parse_hosts(raw)
    assert h.placement([1, 2, 3, 4]) == {"a": (), "b": (2, 3), "c": (1, 4)}
    with pytest.raises(ScenarioError, match=r"host\[2\]\.vehicles: vehicle 4 is not in"):
        h.placement([1, 2, 3])


@pytest.mark.parametrize(("change", "field", "what"), [
    ({"shim": "z"}, "shim", "expected one of the hosts"),
    ({"logger": 3}, "logger", "found integer 3"),
    ({"port": 0}, "port", "in \\[1, 65535\\]"),
    ({"colour": "red"}, "colour", "unknown field"),
    ({"host": []}, "host", "at least one"),
    ({"lab": {"name": "Bad!"}}, "lab.name", "lab name"),
    ({"lab": {"name": "lab", "prefix_len": 31}}, "lab.prefix_len", "in \\[8, 30\\]"),
])
def test_bad_top_level_fields_are_named(change: dict[str, Any], field: str, what: str) -> None:
    with pytest.raises(ScenarioError, match=what) as exc:
        parse_hosts(_hosts(**change))
    assert exc.value.field == field


@pytest.mark.parametrize(("host", "field", "what"), [
    ({"name": "a", "address": "10.0.0.9"}, "host[3].name", "duplicate host"),
    ({"name": "d", "address": "10.0.0.1"}, "host[3].address", "duplicate address"),
    ({"name": "d", "address": "127.0.0.1"}, "host[3].address", "not a host address"),
    ({"name": "d", "address": "10.0.0.300"}, "host[3].address", "expected an IPv4"),
    ({"name": "d"}, "host[3].address", "missing"),
    ({"name": "D1", "address": "10.0.0.4"}, "host[3].name", "lower-case"),
    ({"name": "d", "address": "10.0.0.4", "vehicles": "all"}, "host[3].vehicles", "spread"),
    ({"name": "d", "address": "10.0.0.4", "vehicles": [0]}, "host[3].vehicles[0]", ">= 1"),
    ({"name": "d", "address": "10.0.0.4", "cpu": 2}, "host[3].cpu", "unknown field"),
])
def test_bad_host_fields_are_named(host: dict[str, Any], field: str, what: str) -> None:
    raw = _hosts()
    raw["host"].append(host)
    with pytest.raises(ScenarioError, match=what) as exc:
        parse_hosts(raw)
    assert exc.value.field == field


def test_lab_addresses_must_share_one_subnet() -> None:
    raw = _hosts(lab={"name": "t", "prefix_len": 24})
    raw["host"][2]["address"] = "10.0.1.3"
    with pytest.raises(ScenarioError, match="not in one /24 subnet"):
        parse_hosts(raw)


def test_no_spreading_host_leaves_vehicles_nowhere() -> None:
    raw = _hosts()
    for h in raw["host"]:
        h.pop("vehicles", None)
    with pytest.raises(ScenarioError, match=r"vehicles \[1, 2, 3\] run on no host"):
        parse_hosts(raw).placement([1, 2, 3])


def test_cli_names_the_bad_field(tmp_path: Path) -> None:
    from cpf.cli import main

    bad = tmp_path / "h.toml"
    bad.write_text('shim = "h9"\n[[host]]\nname = "h1"\naddress = "10.1.1.1"\n')
    assert main(["deploy", "render", str(ROOT / "scenarios" / "paper.toml"), str(bad),
                 "--out", str(tmp_path / "b")]) == 2


def test_a_bundle_holds_only_the_credentials_of_its_own_processes(tmp_path: Path) -> None:
    """issue 11: a host never holds another host's vehicle secrets; the shim's host holds
    the operator's and checks the other routers' link passwords."""
    hosts = load_hosts(THREE)
    b = render_bundles(ROOT / "scenarios" / "paper.toml", hosts, tmp_path / "b")
    held = {h: bundle_secrets(d) for h, d in b.hosts.items()}
    assert set(held["h1"]) == {"logger", "operator", "router-h2", "router-h3"}
    assert set(held["h2"]) == {"vehicle-1", "vehicle-3", "router-h2"}
    assert set(held["h3"]) == {"vehicle-2", "router-h3"}
    # one password per user across the bundles (the link password h2 presents is the one
    # h1 checks), and no password of one host's process appears anywhere else
    pw = {u: p for s in held.values() for u, p in s.items()}
    for h, s in held.items():
        assert all(pw[u] == p for u, p in s.items())
        others = {p for g, t in held.items() if g != h for u, p in t.items()
                  if not u.startswith("router-")}
        mine = {p for u, p in s.items() if not u.startswith("router-")}
        assert not mine & others, h
    # only h1 listens beyond loopback; h2/h3 connect to it and name its link by its id
    cfg = {h: json.loads((d / ROUTER_FILE).read_text()) for h, d in b.hosts.items()}
    assert cfg["h1"]["listen"]["endpoints"] == ["tcp/127.0.0.1:7448", "tcp/10.77.3.1:7447"]
    assert cfg["h2"]["listen"]["endpoints"] == ["tcp/127.0.0.1:7448"]
    assert cfg["h2"]["connect"]["endpoints"] == ["tcp/10.77.3.1:7447"]
    assert cfg["h3"]["access_control"]["subjects"][-1]["zids"] == [cfg["h1"]["id"]]
    for c in cfg.values():
        assert c["scouting"]["multicast"]["enabled"] is False
        assert c["scouting"]["gossip"]["enabled"] is False
        assert c["access_control"]["default_permission"] == "deny"
    # the shim's router confines each link to what the processes behind it may do
    link_keys = {k for r in cfg["h1"]["access_control"]["rules"] if r["id"].endswith("router-h3")
                 for k in r["key_exprs"]}
    assert f"cpf/{b.fleet}/vehicle/2/chi" in link_keys
    assert not any("/vehicle/1/" in k or "/vehicle/3/" in k for k in link_keys)
    # only the host's own vehicles' setups
    assert sorted(p.name for p in (b.hosts["h2"] / "setup").iterdir()) == [
        "vehicle-1.pkl", "vehicle-3.pkl"]
    assert read_host_part(b.hosts["h2"]).local == ("vehicle-1", "vehicle-3")
    assert "[program:router]" in (b.hosts["h2"] / "supervisord.conf").read_text()
    assert "[program:shim]" not in (b.hosts["h2"] / "supervisord.conf").read_text()


def test_router_configs_take_only_valid_zenoh_ids() -> None:
    """zenoh 1.10 refuses a hex id with a leading 0: the builders refuse it first, and the
    ids the bundles draw never have one (drawn many times)."""
    from cpf.network.zenoh_config import ZenohConfigError, host_router_config_dict

    def cfg(zid: str) -> dict[str, Any]:
        return host_router_config_dict(local_port=7448, credentials_file="/x",
                                       acl=(), zid=zid)

    import zenoh

    good = cfg("9fa1")
    zenoh.Config.from_json5(json.dumps(good))  # accepted by zenoh itself
    with pytest.raises(ZenohConfigError, match="not starting with 0"):
        cfg("0952bd2ca992e490")
    from cpf.deploy.bundle import draw_zid

    ids = [draw_zid() for _ in range(2000)]
    assert all(len(i) == 16 and i[0] != "0" for i in ids)
    cfg(ids[0])
