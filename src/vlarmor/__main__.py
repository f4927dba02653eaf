import sys

from vlarmor.cli import main

sys.exit(main())
