"""The project's own tooling, run from the repository root (`python -m tools.NAME`) and never
installed: `refresh_docs` regenerates the documentation's generated blocks, `mutate_stops`
proves every stop path of the runtime is held by a test (run by `make test`),
`systemd_kill_paths` runs the unit's kill paths under a real systemd, in a sandbox,
`bundled_models` tables the bundled models' training from their metadata."""
