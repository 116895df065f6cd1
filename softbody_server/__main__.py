from softbody_server.cli import main

raise SystemExit(main())
