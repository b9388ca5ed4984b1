import sys

from dmdl.cli import main

sys.exit(main())
