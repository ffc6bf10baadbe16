from activeface.cli import main

raise SystemExit(main())
