#!/bin/sh
# Certificates for examples/zenoh-secure (docs/security.md): a lab CA, the robot's certificate (CN robot,
# valid for localhost, 127.0.0.1 and the names given as arguments) and the planner's (CN planner), in certs/.
# Keep certs/ca.key off the robot PC and the planner's machine: whoever has it can make a planner.
#   sh make-certs.sh                       # a robot PC reached as localhost only
#   sh make-certs.sh robot-pc 192.168.1.20 # the names and addresses the planner connects to
set -eu
days=${DAYS:-365}
mkdir -p certs
cd certs
names="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    case $name in
        *[!0-9.]*) names="$names,DNS:$name" ;;
        *) names="$names,IP:$name" ;;
    esac
done
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout ca.key -out ca.pem \
    -days "$days" -subj /CN=khepera-lab-ca 2>/dev/null
for who in robot planner; do
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$who.key" -out "$who.csr" \
        -subj "/CN=$who" 2>/dev/null
    printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n' "$names" > "$who.ext"
    openssl x509 -req -in "$who.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$who.pem" -days "$days" \
        -extfile "$who.ext" 2>/dev/null
    rm -f "$who.csr" "$who.ext"
done
chmod 600 ./*.key
echo "certs/: ca.pem, robot.pem + robot.key (the robot PC), planner.pem + planner.key (the planner); ca.key: keep it apart"
