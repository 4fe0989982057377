"""Deploying a site over several hosts: `conga certs` (a CA and one identity per role) and
`conga deploy` (every host's Zenoh config, systemd units and a README). The plan itself is pure
and lives in :mod:`conga.hostplan`, :mod:`conga.acl` and :mod:`conga.zenoh_files`."""
