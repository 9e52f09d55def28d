import sys

from lbdu_gtsam.cli import main

sys.exit(main())
