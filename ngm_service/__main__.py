from ngm_service.cli import main

raise SystemExit(main())
