import sys

from opal_jax.cli import main

sys.exit(main())
