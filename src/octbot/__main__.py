from octbot.cli import main

raise SystemExit(main())
