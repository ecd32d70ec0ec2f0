import sys

from mpitof.cli.main import main

sys.exit(main())
