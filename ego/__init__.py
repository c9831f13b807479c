"""The fusion side: pose registry, transform and fusion, forecaster, and the coop-ego daemon."""
