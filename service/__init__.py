"""crowdpath service: a thin HTTP layer over the core planning library."""
