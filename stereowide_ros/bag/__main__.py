import sys

from ..cli.bag import main

sys.exit(main())
