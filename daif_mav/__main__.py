from daif_mav.cli import main
import sys
sys.exit(main())
