"""A client machine needs neither the compiled core nor pyserial: `import piezod.client`
loads neither (in a fresh interpreter, so nothing this test run imported counts)."""

import json

from helpers import python_c

CODE = ("import json, sys; import piezod.client; "
        "print(json.dumps(sorted(m for m in sys.modules "
        "if m in ('piezod._core', 'serial') or m.startswith(('piezod._core.', 'serial.', "
        "'piezod.core', 'piezod.hw', 'piezod.daemon')))))")


def test_importing_the_client_loads_neither_the_core_nor_serial():
    r = python_c(CODE)
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout)
    assert "piezod._core" not in loaded and "serial" not in loaded, loaded
    assert loaded == [], f"the client pulled in {loaded}"
