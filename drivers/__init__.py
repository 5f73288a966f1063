"""Device drivers: camera/, plc/, encoder/. Each holds a small base class and backends registered by
name and imported lazily, so a missing SDK never breaks ``import appliance``."""
