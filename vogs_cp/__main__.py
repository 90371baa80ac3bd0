from vogs_cp.cli import main

raise SystemExit(main())
