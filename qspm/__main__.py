import sys

from qspm.cli import main

sys.exit(main())
