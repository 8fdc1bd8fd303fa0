from deploy.scenario_gen import main

raise SystemExit(main())
