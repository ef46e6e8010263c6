"""Builders of tiny captures and runs that several test modules share (importable as `helpers.*`: pytest puts
`tests/` on the path, pyproject.toml `pythonpath`)."""
