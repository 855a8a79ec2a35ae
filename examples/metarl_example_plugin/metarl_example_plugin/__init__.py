"""An example metarl plugin: ``pip install -e examples/metarl_example_plugin``, then every recipe knows the controller
``example_zero_ff``, the plant ``example_pendulum`` and the benchmark scenario ``example_tiny`` (metarl.plugins)."""
