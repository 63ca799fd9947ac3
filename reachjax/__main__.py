import sys

from reachjax.cli import main

sys.exit(main())
