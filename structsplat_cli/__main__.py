from structsplat_cli.main import main

main()
