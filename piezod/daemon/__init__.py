"""The daemon: its life cycle, its sockets and commands, its configuration."""
