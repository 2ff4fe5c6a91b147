from ibmvs_cli.main import main

main()
