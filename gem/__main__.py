from gem.cli import main

raise SystemExit(main())
