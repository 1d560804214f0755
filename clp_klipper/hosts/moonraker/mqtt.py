"""clp's results on MQTT, through Moonraker's own `[mqtt]` component.

No broker client of ours: the component looks Moonraker's `mqtt` component up in
`component_init` and, when the user has configured `[mqtt]`, publishes

* `<prefix>/layer` for every layer (inspected, corrected, not judged, skipped),
* `<prefix>/print` (retained) when a print's report is closed,
* `<prefix>/status` (retained) when a print starts and ends,

where `<prefix>` is `mqtt_topic` with `{instance}` replaced by Moonraker's
`[mqtt] instance_name` (default: the host name). Optionally Home Assistant
discovery configs for a few sensors (retained, under `homeassistant/`).

A publish is never awaited on the layer's path: Moonraker's publish returns a
future that resolves on the broker's acknowledgement when `default_qos` is 1 or
2, and a broker that is slow or gone must never hold a print. A message sent
while the broker is unreachable is counted as dropped (paho would queue QoS >= 1
messages without bound), and said once in Moonraker's log per outage.
"""
from __future__ import annotations

import logging
import re
import time
from typing import Any

from .history import job_figures

log = logging.getLogger("clp_klipper")

LAYER_KEYS = ("layer", "hold", "z", "judged", "defects_before", "defects_after", "passes", "corrected",
              "escalated", "skipped", "error", "outcome", "hold_s", "correct_s")
# Home Assistant sensors: (object id, name, topic leaf, value template, unit)
HA_SENSORS = (
    ("last_layer", "Last inspected layer", "layer", "{{ value_json.layer }}", None),
    ("last_layer_defects", "Defects on the last layer", "layer", "{{ value_json.defects_before | default(0, true) }}", None),
    ("last_layer_outcome", "Last layer outcome", "layer", "{{ value_json.verdict }}", None),
    ("layers_corrected", "Layers corrected (last print)", "print", "{{ value_json.layers_corrected }}", None),
    ("defects_left", "Defects left (last print)", "print", "{{ value_json.defects_left }}", None),
    ("state", "clp state", "status", "{{ value_json.state }}", None),
)


def verdict(entry: dict) -> str:
    """One word for a layer: clean, corrected, not_judged, not_inspected."""
    if entry.get("error"):
        return "not_judged"
    if entry.get("skipped"):
        return "not_inspected"
    if not entry.get("judged"):
        return "not_judged"
    return "corrected" if entry.get("corrected") else "clean"


def layer_payload(entry: dict, filename: str | None, job_id: str | None) -> dict:
    out: dict[str, Any] = {k: entry.get(k) for k in LAYER_KEYS if k in entry}
    out.update(verdict=verdict(entry), filename=filename, job_id=job_id, time=round(time.time(), 3))
    return out


def print_payload(meta: dict) -> dict:
    """The per-print message: the same figures as Moonraker's job history fields."""
    layers = meta.get("layers") or []
    out: dict[str, Any] = {k: meta.get(k) for k in ("filename", "job_id", "state", "started", "finished")}
    out["layers"] = len(layers)
    out.update(job_figures(layers))
    out["layers_not_judged"] = sum(1 for e in layers if verdict(e) in ("not_judged", "not_inspected"))
    out["summary"] = meta.get("summary")
    return out


def topic_prefix(template: str, instance: str) -> str:
    prefix = template.replace("{instance}", instance).strip("/")
    if not prefix or re.search(r"[+#]", prefix):
        raise ValueError(f"mqtt_topic {template!r} gives {prefix!r}: a topic needs a name and no + or #")
    return prefix


class MqttResults:
    """Publishes per-layer and per-print results; attached in component_init."""

    def __init__(self, server, topic: str = "{instance}/clp", discovery: bool = False) -> None:
        self.server = server
        self.template = topic
        self.discovery = discovery
        self.mqtt = None
        self.prefix: str | None = None
        self.published = 0
        self.dropped = 0
        self.failed = 0
        self.last_error: str | None = None
        self._outage_said = False

    def attach(self) -> bool:
        """Find Moonraker's [mqtt]; False (and nothing published) when it is not configured."""
        self.mqtt = self.server.lookup_component("mqtt", None)
        if self.mqtt is None:
            return False
        try:
            self.prefix = topic_prefix(self.template, self.mqtt.get_instance_name())
        except ValueError as exc:
            self.mqtt = None
            self.server.add_warning(f"[clp_klipper] {exc}: clp publishes nothing on MQTT")
            return False
        if self.discovery:
            self.server.register_event_handler("mqtt:connected", self._publish_discovery)
            if self.mqtt.is_connected():
                self._publish_discovery()
        return True

    # ---- what the component tells us --------------------------------------------
    def layer(self, entry: dict, filename: str | None = None, job_id: str | None = None) -> None:
        self._publish("layer", layer_payload(entry, filename, job_id))

    def print_done(self, meta: dict) -> None:
        self._publish("print", print_payload(meta), retain=True)
        self.status("idle", meta.get("filename"))

    def status(self, state: str, filename: str | None = None) -> None:
        self._publish("status", {"state": state, "filename": filename, "time": round(time.time(), 3)}, retain=True)

    def state(self) -> dict:
        return {"configured": self.mqtt is not None, "topic": self.prefix,
                "connected": bool(self.mqtt is not None and self.mqtt.is_connected()),
                "published": self.published, "dropped": self.dropped, "failed": self.failed,
                "last_error": self.last_error}

    # ---- publishing ---------------------------------------------------------------
    def _publish(self, leaf: str, payload: Any, retain: bool = False, topic: str | None = None) -> None:
        if self.mqtt is None:
            return
        if not self.mqtt.is_connected():
            self.dropped += 1
            if not self._outage_said:
                self._outage_said = True
                log.warning("clp_klipper: the MQTT broker is not connected: clp's results are not published "
                            "until it is (the print is not held)")
            return
        self._outage_said = False
        try:
            fut = self.mqtt.publish_topic(topic or f"{self.prefix}/{leaf}", payload, retain=retain)
        except Exception as exc:  # noqa: BLE001 - a publish never reaches the print
            self._failed(exc)
            return
        self.published += 1
        fut.add_done_callback(self._done)    # never awaited: a QoS >= 1 ack must not hold a layer

    def _done(self, fut) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None:
            self._failed(exc)

    def _failed(self, exc: BaseException) -> None:
        self.failed += 1
        self.last_error = str(exc)
        log.warning("clp_klipper: MQTT publish failed: %s", exc)

    def _publish_discovery(self) -> None:
        """Home Assistant MQTT discovery: one retained config per sensor, one device per instance."""
        if self.mqtt is None or self.prefix is None:
            return
        node = re.sub(r"[^A-Za-z0-9_-]", "_", self.prefix)
        device = {"identifiers": [f"clp_{node}"], "name": f"clp {self.prefix.split('/')[0]}",
                  "manufacturer": "clp-klipper", "model": "closed-loop layer inspection"}
        for obj, name, leaf, tmpl, unit in HA_SENSORS:
            cfg: dict[str, Any] = {"name": name, "unique_id": f"clp_{node}_{obj}", "object_id": f"clp_{node}_{obj}",
                                   "state_topic": f"{self.prefix}/{leaf}", "value_template": tmpl, "device": device}
            if unit:
                cfg["unit_of_measurement"] = unit
            self._publish("", cfg, retain=True, topic=f"homeassistant/sensor/clp_{node}/{obj}/config")
