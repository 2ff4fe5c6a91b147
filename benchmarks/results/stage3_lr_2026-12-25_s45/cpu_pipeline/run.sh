for ks in room:7001 room:7002 room:7003 object:7001 object:7002 object:7003; do
  k=${ks%%:*}; s=${ks#*:}; n=${k}$s
  python -m ibmvs_cli synth --out $n --kind $k --views 10 --size 640x480 --seed $s --device cpu > synth_$n.log 2>&1
  python -m ibmvs_cli reconstruct --images $n/images --sparse $n/sparse/0 --out $n.ply --workspace ws_$n --device cpu --no-previews --json > r_$n.json 2> r_$n.log
  python -m ibmvs_cli eval depth --pred ws_$n --gt $n/gt/depth --kind photometric --json > eval_$n.json 2>&1
  echo "$n done $(date +%T)"
done
