import sys

from vio.cli import main

sys.exit(main())
