"""The Flower ClientApp (render the site's data once, train one local epoch per round) and the
`client` command. Arrives with the federation; nothing here yet."""
