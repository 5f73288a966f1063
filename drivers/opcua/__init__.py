"""OPC UA server of the appliance's state for SCADA (``drivers/opcua/server.py``, docs/integrator.md)."""
