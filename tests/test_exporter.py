"""The Prometheus exporter: /metrics during a cracked run, parsed with prometheus_client's
parser; the alerting rules under promtool; the Grafana dashboard asks for series that exist."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families
from prometheus_client.samples import Sample

from tests.conftest import ROOT, Spawn, free_port, wait_alive
from tests.test_monitor_process import start

RULES = ROOT / "deploy" / "prometheus" / "alerts.yml"
GRAFANA = ROOT / "deploy" / "grafana" / "meshguard.json"
ONSET = 20


def scrape(port: int) -> dict[str, list[Sample]]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as reply:
        text = reply.read().decode()
    out: dict[str, list[Sample]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out.setdefault(sample.name, []).append(sample)
    return out


def scrape_until(port: int, predicate: object, timeout: float) -> dict[str, list[Sample]]:
    deadline = time.monotonic() + timeout
    last: dict[str, list[Sample]] = {}
    while time.monotonic() < deadline:
        try:
            last = scrape(port)
        except OSError:
            last = {}
        if predicate(last):  # type: ignore[operator]
            return last
        time.sleep(0.2)
    raise AssertionError(f"/metrics never satisfied the condition; last names {sorted(last)}")


def tooth_alarm(metrics: dict[str, list[Sample]]) -> bool:
    return any(s.labels == {"rig": "rig1", "kind": "tooth_fault", "severity": "alarm"}
               and s.value == 1.0 for s in metrics.get("meshguard_alerts_active", []))


def test_metrics_during_a_cracked_run(router: str, spawn: Spawn, client: zenoh.Session,
                                      tmp_path: Path) -> None:
    port = free_port()
    spawn("run", "exporter", "--router", router, "--port", str(port))
    wait_alive(client, "rig1", "exporter", timeout=60)
    start(spawn, router, client, tmp_path, {"plant": {"scenario": "cracked",
                                                      "fault_onset_rev": ONSET}}, revs=None,
          plant=("--speed", "5"))
    metrics = scrape_until(port, tooth_alarm, 180)
    indicators = {s.labels["name"]: s for s in metrics["meshguard_indicator"]}
    for name in ("kurtosis", "crest_factor", "fm4", "residual_ratio", "rms"):
        assert indicators[name].labels["rig"] == "rig1"
    assert indicators["residual_ratio"].value > 1.5  # the crack rings above its baseline
    assert indicators["fault_angle_deg"].value == pytest.approx(190.0, abs=5.0)
    orders = {s.labels["order"] for s in metrics["meshguard_error_amplitude_db"]
              if s.labels["rig"] == "rig1"}
    assert orders == {"16", "32", "48"}
    mode = [s.labels["mode"] for s in metrics["meshguard_controller_mode"] if s.value == 1.0]
    assert mode == ["adaptive"]
    up = {s.labels["service"]: s.value for s in metrics["meshguard_service_up"]}
    assert up["plant"] == up["monitor"] == up["controller"] == up["allocator"] == 1.0
    assert "meshguard_late_commands_total" in metrics
    assert {s.labels["service"] for s in metrics["meshguard_rejected_messages_total"]} >= {
        "controller", "allocator", "monitor"}
    raised = [s for s in metrics["meshguard_alerts_total"]
              if s.labels.get("kind") == "tooth_fault"]
    assert raised and raised[0].value == 1.0


def test_alerting_rules_pass_promtool() -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian's prometheus package; "
                    "scripts/ensure-chromium.sh installs it as root)")
    proc = subprocess.run([promtool, "check", "rules", str(RULES)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS: 6 rules found" in proc.stdout


def exported_names() -> set[str]:
    """Every series name the exporter can expose, from its docstring's table."""
    from meshguard.services.exporter import service

    doc = service.__doc__ or ""
    names = set(re.findall(r"^(meshguard_\w+)", doc, flags=re.M))
    return names | set(re.findall(r"``(meshguard_\w+)``", doc))


def test_rules_and_grafana_ask_only_for_exported_series() -> None:
    names = exported_names()
    assert "meshguard_alerts_active" in names and "meshguard_indicator" in names
    grafana = json.loads(GRAFANA.read_text())
    exprs = [t["expr"] for p in grafana["panels"] for t in p["targets"]]
    exprs += re.findall(r"expr: (.+)", RULES.read_text())
    assert len(exprs) > 10
    for expr in exprs:
        for name in re.findall(r"\b(meshguard_\w+)", expr):
            assert name in names, f"{name} (in {expr!r}) is not exported"
    for kind in ("tooth_fault", "indicator_excursion", "control_diverged", "watchdog"):
        assert f'kind="{kind}"' in RULES.read_text()
