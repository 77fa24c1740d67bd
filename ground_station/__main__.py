from sprayswarm.process import hard_exit

from .cli import main

hard_exit(main())
