from rcmact_cli.cli import main

main()
