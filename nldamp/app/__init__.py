"""The composition root: what a run is made of (config, session), and the reports built from the parts."""
