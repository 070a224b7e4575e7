"""The growing-action-space testbed (issue 17; SPEC §3.5): tasks where exploring at the finest
action resolution is hard, for GAS against the finest level alone."""
