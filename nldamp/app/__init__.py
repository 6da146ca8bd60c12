"""The composition root (docs/architecture.md): what to run (spec: a RunSpec, from the flags or a config
file), the parts it is built into (build, devices), the session and the service that run it, and the
studies and reports made of them (study, tune, report, plots) — everything the CLI prints."""
