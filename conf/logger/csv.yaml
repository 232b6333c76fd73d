# Lightning CSVLogger: <run folder>/logs/<family>/<view_set>/csv/<models>/metrics.csv
name: csv
