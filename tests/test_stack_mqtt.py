"""clp's results on MQTT through Moonraker's own [mqtt] component, on the real stack.

A real Mosquitto broker (Debian's `mosquitto`, started by this test on a free
port), two real Moonraker + Klippy stacks with their own `[mqtt] instance_name`
(two printers of a farm) and one subscriber (paho-mqtt, the client Moonraker
itself uses) that sees both. A third stack points at a port where no broker
listens: its print goes on as usual and clp says what it dropped.
`camera: sim` is the only stand-in (no camera here).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from stack import Stack, first_layers, free_port

pytestmark = pytest.mark.stack

LAYERS = 3
OPTIONS = {"camera": "sim", "sim_preset": "poor", "sim_seed": 2}


def _mqtt_conf(port: int, instance: str) -> str:
    return f"""[mqtt]
address: 127.0.0.1
port: {port}
instance_name: {instance}
enable_moonraker_api: False
"""


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(exe).exists():
        pytest.fail("mosquitto is not installed: run `./run setup` (it installs Debian's mosquitto)")
    tmp = tmp_path_factory.mktemp("mosquitto")
    port = free_port()
    conf = tmp / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = subprocess.Popen([exe, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=open(tmp / "mosquitto.log", "wb"))
    try:
        _wait_port(port)
        yield port
    finally:
        proc.terminate()
        proc.wait(10)


def _wait_port(port: int, timeout: float = 10.0) -> None:
    import socket
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on port {port}")


class Subscriber:
    """Everything published under `+/clp/#` and `homeassistant/#`, with its retain flag."""

    def __init__(self, port: int):
        import paho.mqtt.client as mqtt
        self.messages: list[tuple[str, dict, bool]] = []
        self.lock = threading.Lock()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"clp-test-{port}")
        self.client.on_message = self._on_message
        connected = threading.Event()
        self.client.on_connect = lambda *a: connected.set()
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        assert connected.wait(10), "the subscriber could not connect to mosquitto"
        self.client.subscribe([("+/clp/#", 0), ("homeassistant/#", 0)])

    def _on_message(self, client, userdata, msg) -> None:
        with self.lock:
            self.messages.append((msg.topic, json.loads(msg.payload), bool(msg.retain)))

    def on(self, topic: str) -> list[dict]:
        with self.lock:
            return [p for t, p, _ in self.messages if t == topic]

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def _print(st: Stack, src: Path) -> dict:
    st.upload(src)
    st.post("/printer/print/start", filename=src.name)
    assert st.wait_print_state("complete", timeout=180) == "complete"
    st.wait_until(lambda: (st.get("/server/clp/status")["print"] or {}).get("active") is False, timeout=60,
                  what="the report to be written")
    return st.get("/server/clp/status")


@pytest.fixture(scope="module")
def farm(tmp_path_factory, bundled_bellow, broker):
    """Two printers on one broker, printed one after the other, and what one subscriber saw."""
    sub = Subscriber(broker)
    tmp = tmp_path_factory.mktemp("stack-mqtt")
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_mqtt.gcode", LAYERS)
    out = {}
    try:
        for name, extra in (("printer-a", {"mqtt_discovery": "True"}), ("printer-b", {})):
            with Stack(tmp / name, clp_options={**OPTIONS, **extra}, extra_moonraker_conf=_mqtt_conf(broker, name)) as st:
                st.wait_until(lambda: st.get("/server/clp/status")["mqtt"]["connected"], timeout=30,
                              what="Moonraker's [mqtt] to connect")
                status = _print(st, src)
                st.wait_until(lambda: len(sub.on(f"{name}/clp/print")) >= 1, timeout=10, what=f"{name}'s print message")
                out[name] = {"status": status, "report": st.get("/server/clp/report")["report"]}
        time.sleep(0.3)
        out["messages"] = list(sub.messages)
        yield out, sub
    finally:
        sub.close()


def test_each_printer_publishes_under_its_instance_name(farm):
    out, sub = farm
    for name in ("printer-a", "printer-b"):
        layers = sub.on(f"{name}/clp/layer")
        assert [p["layer"] for p in layers] == list(range(1, LAYERS + 1)), layers
        report = {l["index"]: l for l in out[name]["report"]["layers"]}
        for p in layers:
            assert p["filename"] == "bellow_mqtt.gcode"
            assert p["verdict"] in ("clean", "corrected", "not_judged", "not_inspected")
            rec = report[p["layer"]]
            assert p["defects_before"] == rec["defects_before"]
            assert p["corrected"] == rec["corrected"]
            assert p["verdict"] == ("corrected" if rec["corrected"] else "clean")
        states = [p["state"] for p in sub.on(f"{name}/clp/status")]
        assert states[:1] == ["printing"] and states[-1] == "idle", states
        st = out[name]["status"]["mqtt"]
        assert st["topic"] == f"{name}/clp" and st["connected"] and st["dropped"] == 0 and st["failed"] == 0
        assert st["published"] >= LAYERS + 2


def test_print_message_is_retained_and_matches_the_report(farm, broker):
    out, _ = farm
    for name in ("printer-a", "printer-b"):
        layers = out[name]["report"]["layers"]
        judged = [l for l in layers if l["judged"]]
        # a subscriber that comes later still gets the last print (retained)
        late = Subscriber(broker)
        try:
            deadline = time.monotonic() + 5
            while not late.on(f"{name}/clp/print") and time.monotonic() < deadline:
                time.sleep(0.05)
            msg = late.on(f"{name}/clp/print")
        finally:
            late.close()
        assert len(msg) == 1, msg
        p = msg[0]
        assert p["state"] == "complete" and p["layers"] == LAYERS and p["job_id"]
        assert p["layers_inspected"] == len(judged)
        assert p["layers_corrected"] == sum(1 for l in layers if l["corrected"])
        assert p["defects_found"] == sum(l["defects_before"] for l in judged)
        assert p["layers_corrected"] >= 1, "the poor preset corrects at least one of these layers"


def test_home_assistant_discovery_where_asked(farm, broker):
    out, sub = farm
    live = [(t, p) for t, p, _ in out["messages"] if t.startswith("homeassistant/")]
    assert live, "no discovery config published"
    assert all("printer-a" in t for t, _ in live), "printer-b did not ask for discovery"
    states = {p["state_topic"] for _, p in live}
    assert states == {"printer-a/clp/layer", "printer-a/clp/print", "printer-a/clp/status"}
    # retained: Home Assistant started later still finds the sensors
    late = Subscriber(broker)
    try:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len({t for t, *_ in late.messages if t.startswith("homeassistant/")}) < len(live):
            time.sleep(0.05)
        kept = {t: p for t, p, retain in late.messages if t.startswith("homeassistant/") and retain}
    finally:
        late.close()
    assert set(kept) == {t for t, _ in live}
    assert len({p["unique_id"] for p in kept.values()}) == len(kept)


def test_an_unreachable_broker_never_holds_the_print(tmp_path, bundled_bellow):
    dead = free_port()        # nothing listens here
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_nobroker.gcode", LAYERS)
    with Stack(tmp_path, clp_options=OPTIONS, extra_moonraker_conf=_mqtt_conf(dead, "printer-c")) as st:
        status = _print(st, src)
        hold = st.hold()
        assert hold["watchdog"] == 0 and hold["held"] == LAYERS
        assert all(e.get("judged") for e in st.get("/server/clp/report")["report"]["layers"])
        m = status["mqtt"]
        assert m["configured"] and not m["connected"]
        assert m["published"] == 0 and m["dropped"] >= LAYERS
        assert "MQTT broker is not connected" in st.logs()


class SilentBroker:
    """A broker that accepts the connection (CONNACK) and then never acknowledges anything:
    with `default_qos: 1` every publish of Moonraker's client waits for a PUBACK that never comes."""

    def __init__(self):
        import socket
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self.received = 0
        self.conns: list = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn) -> None:
        first = True
        while True:
            try:
                data = conn.recv(65536)
            except OSError:
                return
            if not data:
                return
            if first:
                conn.sendall(b"\x20\x02\x00\x00")     # CONNACK, accepted
                first = False
            else:
                self.received += len(data)

    def close(self) -> None:
        for c in self.conns:
            c.close()
        self.sock.close()


def test_a_broker_that_never_acknowledges_never_holds_the_print(tmp_path, bundled_bellow):
    broker = SilentBroker()
    src = first_layers(bundled_bellow(0.3), tmp_path / "bellow_silent.gcode", LAYERS)
    conf = _mqtt_conf(broker.port, "printer-d") + "default_qos: 1\n"
    try:
        with Stack(tmp_path, clp_options=OPTIONS, extra_moonraker_conf=conf) as st:
            st.wait_until(lambda: st.get("/server/clp/status")["mqtt"]["connected"], timeout=30,
                          what="Moonraker's [mqtt] to connect")
            status = _print(st, src)
            hold = st.hold()
            assert hold["watchdog"] == 0 and hold["held"] == LAYERS
            m = status["mqtt"]
            assert m["published"] >= LAYERS and m["failed"] == 0
            assert broker.received > 0, "nothing reached the broker"
            # a publish awaited on the layer's path would wait forever here: the extra's watchdog
            # would end those holds (watchdog > 0) and the layers would not be judged
            assert all(e.get("judged") for e in st.get("/server/clp/report")["report"]["layers"])
    finally:
        broker.close()
