"""The lab: benchmark, model definitions, training, export and conversion, and the test-only locator
backends. It sits above the product and the simulator; the service never imports it."""
