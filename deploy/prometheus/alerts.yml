# Prometheus alerting rules over `meshguard run exporter` (its /metrics, label `rig` per rig).
# Check with: promtool check rules deploy/prometheus/alerts.yml
groups:
  - name: meshguard
    rules:
      - alert: MeshGuardToothFault
        expr: max by (rig, severity) (meshguard_alerts_active{kind="tooth_fault"}) > 0
        labels:
          severity: "{{ $labels.severity }}"
        annotations:
          summary: "Tooth fault on rig {{ $labels.rig }}"
          description: "The monitor located a tooth fault on rig {{ $labels.rig }}; see the dashboard's alert list for its angle and tooth."
      - alert: MeshGuardIndicatorExcursion
        expr: max by (rig, severity) (meshguard_alerts_active{kind="indicator_excursion"}) > 0
        labels:
          severity: "{{ $labels.severity }}"
        annotations:
          summary: "Condition indicator out of its band on rig {{ $labels.rig }}"
          description: "A gear condition indicator left its baseline band on rig {{ $labels.rig }}."
      - alert: MeshGuardControlDiverged
        expr: max by (rig) (meshguard_alerts_active{kind="control_diverged"}) > 0
        labels:
          severity: alarm
        annotations:
          summary: "Vibration controller diverged on rig {{ $labels.rig }}"
          description: "The controller switched itself off (safe state); check the actuators and the secondary-path estimate."
      - alert: MeshGuardWatchdog
        expr: max by (rig) (meshguard_alerts_active{kind="watchdog"}) > 0
        for: 10s
        labels:
          severity: warning
        annotations:
          summary: "Actuators ramped to zero on rig {{ $labels.rig }}"
          description: "No fresh control commands: the allocator's watchdog put the actuators in the safe state."
      - alert: MeshGuardServiceDown
        expr: meshguard_service_up == 0
        for: 30s
        labels:
          severity: alarm
        annotations:
          summary: "{{ $labels.service }} is down on rig {{ $labels.rig }}"
          description: "No liveliness token of {{ $labels.service }} for rig {{ $labels.rig }} for 30 s."
      - alert: MeshGuardExporterDown
        expr: up{job="meshguard"} == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "The MeshGuard exporter is not scraped"
          description: "Prometheus cannot scrape meshguard run exporter ({{ $labels.instance }})."
