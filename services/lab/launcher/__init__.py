"""Running a cluster: `lfi up` starts a run's services as child processes (`Cluster`),
makes their secrets (`lfi credentials`), supervises them and follows the run on the bus."""
