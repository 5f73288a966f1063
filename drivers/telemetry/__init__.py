"""Telemetry to the plant: MQTT (``mqtt.py``, paho-mqtt: imported only where MQTT is configured)."""
