import sys

from modpkm_cnc.cli import main

sys.exit(main())
