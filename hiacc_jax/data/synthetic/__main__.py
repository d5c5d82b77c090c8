"""``python -m hiacc_jax.data.synthetic OUT --frames N --seed S``: see :mod:`.cli`."""

import sys

from hiacc_jax.data.synthetic.cli import main

if __name__ == "__main__":
    sys.exit(main())
