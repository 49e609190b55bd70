from sb3_vpcpm.cli import main

main()
