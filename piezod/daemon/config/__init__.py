"""The daemon's configuration file: one TOML schema, every problem reported with its line.

`load_config(path)` returns a `Config` or raises `ConfigError`, whose `problems` list names
each unknown key (with a did-you-mean), wrong type, missing unit, out-of-range value and
inconsistent limit, with the line it is on.  `piezod check-config` prints them; the daemon
refuses to start on the same errors.  Command-line flags override the file (`Config.override`).

Values with a physical unit are strings such as "1 kHz", "2 nm", "150 V"; SI inside.
The commented example with every option is systemd/piezod.toml.example.

schema: the option table; load: reading and converting; checks: the cross-checks and
derived values; example: the example file.
"""

from piezod.daemon.config.example import example_text
from piezod.daemon.config.load import (Config, ConfigError, Problem, key_lines, load_config,
                                       parse_config)
from piezod.daemon.config.schema import SCHEMA, Opt

__all__ = ["Config", "ConfigError", "Problem", "Opt", "SCHEMA", "key_lines", "load_config",
           "parse_config", "example_text"]
